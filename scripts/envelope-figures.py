#!/usr/bin/env python3
"""Issue 10's figures for every shipped scenario: the largest torque rate per arm, the
largest K_Px eigenvalue (real part) and grasp stiffness over the phases, each gain event's
largest excursion under the default envelope and unbounded, the tank's lowest level and
the largest internal-wrench error (predicted vs the plant's).

Usage: scripts/envelope-figures.py [path/to/dyad]   (default target/release/dyad)
The unbounded runs are copies of the files (in a temporary directory) with
omega_max = "unbounded" and grasp_stiffness_max = "unbounded" on every robot.
"""
import json, os, re, subprocess, sys, tempfile

DYAD = sys.argv[1] if len(sys.argv) > 1 else "target/release/dyad"
DIR = "config/scenarios"


def run(path):
    out = subprocess.run([DYAD, "scenario", "run", "--json", path], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def unbounded(path, tmp):
    text = open(path).read()
    text = re.sub(r"^(\[\[robots\]\])$",
                  r'\1\nomega_max = "unbounded"\ngrasp_stiffness_max = "unbounded"',
                  text, flags=re.M)
    out = os.path.join(tmp, os.path.basename(path))
    open(out, "w").write(text)
    return out


def excursions(report):
    return [e["max_excursion"] * 1e6 for e in report["events"]]


def main():
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in sorted(os.listdir(DIR)):
            if not name.endswith(".toml"):
                continue
            path = os.path.join(DIR, name)
            r = run(path)
            u = run(unbounded(path, tmp)) if r["events"] else None
            rate = {a["name"]: max(a["max_torque_rate"]) for a in r["arms"]}
            tank = {a["name"]: a["tank"]["lowest"] for a in r["arms"] if a.get("tank")}
            eig, grasp = {}, {}
            eig_u = {}
            for ph in (u["phases"] if u else []):
                for arm, use in ph["envelope"].items():
                    eig_u[arm] = max(eig_u.get(arm, 0.0), use["kp_eigenvalue_max"])
            for ph in r["phases"]:
                for arm, use in ph["envelope"].items():
                    eig[arm] = max(eig.get(arm, 0.0), use["kp_eigenvalue_max"])
                    t, rot = use["grasp_stiffness_max"]
                    g = grasp.get(arm, (0.0, 0.0))
                    grasp[arm] = (max(g[0], t), max(g[1], rot))
            wrench = max((max(w["error"][0] for w in ph["internal_wrench"])
                          for ph in r["phases"] if ph["internal_wrench"]), default=0.0)
            torque = max((max(w["error"][1] for w in ph["internal_wrench"])
                          for ph in r["phases"] if ph["internal_wrench"]), default=0.0)
            rows.append((name, rate, eig, eig_u, grasp, excursions(r),
                         excursions(u) if u else [], tank, wrench, torque))
    fmt = lambda d, f: ", ".join(f"{k} {f(v)}" for k, v in d.items())
    print("| scenario | max torque rate (N·m/s) | max K_Px eigenvalue (1/s²) | "
          "unbounded | max grasp stiffness (N/m, N·m/rad) | event excursions, default envelope (µm) | "
          "unbounded (µm) | tank lowest (J) | internal wrench error (N, N·m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rate, eig, eig_u, grasp, ex, exu, tank, w, t in rows:
        print(f"| {name[:-5]} | {fmt(rate, lambda v: f'{v:.0f}')} | {fmt(eig, lambda v: f'{v:.0f}')} | "
              f"{fmt(eig_u, lambda v: f'{v:.0f}') or '—'} | "
              f"{fmt(grasp, lambda v: f'{v[0]:.0f} / {v[1]:.1f}')} | "
              f"{', '.join(f'{x:.4f}' for x in ex) or '—'} | {', '.join(f'{x:.4f}' for x in exu) or '—'} | "
              f"{fmt(tank, lambda v: f'{v:.4f}')} | {w:.2e} / {t:.2e} |")


if __name__ == "__main__":
    main()
