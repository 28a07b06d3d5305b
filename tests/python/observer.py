"""A dyad observer in Python (eclipse-zenoh): reads the team status with the observer's
credential, then tries to forge a gain command and a partner state.

    python observer.py DIR/observer.json5 TEAM SECONDS

Prints one JSON line: the first TeamStatus seen (epoch, partner ids) and what was sent.
"""

import json
import sys
import time

import zenoh


def main() -> int:
    config_path, team, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    config = zenoh.Config.from_file(config_path)
    with zenoh.open(config) as session:
        statuses = []
        sub = session.declare_subscriber(
            f"dyad/{team}/team",
            lambda s: statuses.append(json.loads(s.payload.to_string())),
        )
        deadline = time.time() + seconds
        while not statuses and time.time() < deadline:
            time.sleep(0.05)
        if not statuses:
            print(json.dumps({"status": None}))
            return 1
        status = statuses[0]
        epoch = status["epoch"]
        forged = {
            "header": {"schema": 1, "sender": "coordinator", "stamp": 0.0, "seq": 0},
            "target": "right",
            "command_id": 7,
            "epoch": epoch,
            "kp": [[300.0 if i == j else 0.0 for j in range(6)] for i in range(6)],
            "ramp_start": 0.0,
            "ramp_duration": 0.0,
            "reason": "forged by the python observer",
        }
        for _ in range(20):
            session.put(
                f"dyad/{team}/partner/right/gains",
                json.dumps(forged),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
            time.sleep(0.01)
        # A state as left (a copy of left's own, its gains dropped to 100).
        states = []
        watch = session.declare_subscriber(
            f"dyad/{team}/partner/left/state",
            lambda s: states.append(json.loads(s.payload.to_string())),
        )
        while not states and time.time() < deadline:
            time.sleep(0.05)
        forged_states = 0
        if states:
            state = states[0]
            weak = [[100.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
            state["kp"] = weak
            state["own_kp"] = weak
            for _ in range(20):
                session.put(
                    f"dyad/{team}/partner/left/state",
                    json.dumps(state),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )
                forged_states += 1
                time.sleep(0.01)
        watch.undeclare()
        sub.undeclare()
        print(
            json.dumps(
                {
                    "status": {
                        "epoch": epoch,
                        "partners": sorted(p["id"] for p in status["partners"]),
                        "sender": status["header"]["sender"],
                    },
                    "forged_commands": 20,
                    "forged_states": forged_states,
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
