#!/usr/bin/env bash
# dyad across hosts on one Linux machine: one network namespace per host (router,
# coordinator, left arm, right arm, simulator), each linked by a veth pair to a bridge in
# a switch namespace of its own, on the private subnet 10.47.0.0/24 that never leaves the
# namespaces. The services are the compose deployment's: Zenoh's router (`dyad router`)
# with the shipped config/zenoh/router.json5 and every role a client of it over mutual
# TLS (QUIC) with its shipped config/compose/*.toml and the credentials compose's `certs`
# service makes. Only paths differ (the credentials' directory, the scenario's);
# `quic/router:7447` resolves through each namespace's /etc/hosts (/etc/netns/<ns>/hosts).
#
#   sudo scripts/hosts.sh [--dyad PATH] [--duration S] [--dir DIR] [--lockstep]
#                         [--repeat-after S] [--compensate-lost]
#
#   --dyad PATH     the dyad binary (default: target/release/dyad; build it first with
#                   `cargo build --release -p dyad`)
#   --duration S    how long the two-Panda run lasts (default 30 s; the left arm weakens
#                   at 2 s)
#   --dir DIR       where configs, credentials, logs and the trace go (default: a new
#                   temporary directory)
#   --lockstep      the simulator waits for every arm's torque each tick (the shipped
#                   sim config runs in real time; on a small shared machine the agents
#                   cannot answer a 1 kHz simulator through the router in time, and their
#                   safe hold engages — docs/deployment.md)
#   --repeat-after S  with --lockstep: an arm whose torque has not come within S s is
#                   stepped with its last torque repeated (the simulator's
#                   `tick_timeout = S`, `on_tick_timeout = "repeat"`), so that an arm's
#                   host can be cut without failing the run (tests/hosts/ uses 0.02)
#   --compensate-lost  the coordinator's `lost_robot = "compensate"`: a silent arm is
#                   counted as holding nothing and the other stiffened for it
#
# While it runs, cut a host's link at the switch and bring it back, e.g.
#   ip -n dyad-sw-<pid> link set v-coordinator down; sleep 2; ip -n dyad-sw-<pid> link set v-coordinator up
# (the command is printed with the real pid). Ctrl-C or the end of the run stops every
# service and removes the namespaces. Needs root and iproute2.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dyad="$here/target/release/dyad"
duration=30
dir=""
lockstep=false
repeat_after=""
compensate_lost=false
while [ $# -gt 0 ]; do
    case "$1" in
        --dyad) dyad="$2"; shift 2 ;;
        --duration) duration="$2"; shift 2 ;;
        --dir) dir="$2"; shift 2 ;;
        --lockstep) lockstep=true; shift ;;
        --repeat-after) repeat_after="$2"; shift 2 ;;
        --compensate-lost) compensate_lost=true; shift ;;
        -h|--help) sed -n '2,34p' "$0"; exit 0 ;;
        *) echo "hosts.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
[ "$(id -u)" = 0 ] || { echo "hosts.sh: needs root (network namespaces)" >&2; exit 2; }
[ -x "$dyad" ] || { echo "hosts.sh: no dyad binary at $dyad (cargo build --release -p dyad, or --dyad PATH)" >&2; exit 2; }
dyad="$(cd "$(dirname "$dyad")" && pwd)/$(basename "$dyad")"
[ -n "$dir" ] || dir="$(mktemp -d /tmp/dyad-hosts.XXXXXX)"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"

pid=$$
switch="dyad-sw-$pid"
hosts=(router coordinator left right sim)
declare -A addr=([router]=10.47.0.1 [coordinator]=10.47.0.2 [left]=10.47.0.3 [right]=10.47.0.4 [sim]=10.47.0.5)
ns() { echo "dyad-h$pid-$1"; }
mount_point=/etc/dyad/certs
pids=()

cleanup() {
    trap - EXIT INT TERM
    for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    sleep 1
    for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
    for h in "${hosts[@]}"; do
        ip netns delete "$(ns "$h")" 2>/dev/null || true
        rm -rf "/etc/netns/$(ns "$h")"
    done
    ip netns delete "$switch" 2>/dev/null || true
    echo "hosts.sh: stopped; namespaces removed; logs kept in $dir"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# Namespaces an earlier run of this script left behind (its pid gone).
for name in $(ip netns list | awk '{print $1}'); do
    case "$name" in
        dyad-sw-*) old="${name#dyad-sw-}" ;;
        dyad-h*-*) old="${name#dyad-h}"; old="${old%%-*}" ;;
        *) continue ;;
    esac
    if [[ "$old" =~ ^[0-9]+$ ]] && [ "$old" != "$pid" ] && [ ! -e "/proc/$old" ]; then
        echo "hosts.sh: removing $name of an earlier run"
        ip netns delete "$name" || true
        rm -rf "/etc/netns/$name"
    fi
done

# Credentials: compose's `certs` command, into $dir/certs.
certs="$dir/certs"
rm -rf "$certs"
"$dyad" certs init "$certs" --router router --listen 0.0.0.0 --san router --paths-as "$mount_point" >/dev/null

# The shipped configs with only the paths rewritten.
sed "s|$mount_point|$certs|g" "$here/config/zenoh/router.json5" > "$dir/router.json5"
for c in coordinator agent-left agent-right; do
    sed "s|$mount_point|$certs|g" "$here/config/compose/$c.toml" > "$dir/$c.toml"
done
sed "s/^duration = 4.0 /duration = $duration /" "$here/config/scenarios/two-pandas.toml" > "$dir/two-pandas.toml"
sed -e "s|$mount_point|$certs|g" -e "s|\"../scenarios/two-pandas.toml\"|\"$dir/two-pandas.toml\"|" \
    -e "s/^lockstep = false/lockstep = $lockstep/" \
    "$here/config/compose/sim.toml" > "$dir/sim.toml"
if [ -n "$repeat_after" ]; then
    sed -i "s/^lockstep = true\$/lockstep = true\ntick_timeout = $repeat_after\non_tick_timeout = \"repeat\"/" "$dir/sim.toml"
fi
if $compensate_lost; then
    sed -i 's/^sim_world = "dyad"$/sim_world = "dyad"\nlost_robot = "compensate"/' "$dir/coordinator.toml"
fi

# The switch and the hosts.
ip netns add "$switch"
ip -n "$switch" link set lo up
ip -n "$switch" link add br0 type bridge
ip -n "$switch" link set br0 up
for h in "${hosts[@]}"; do
    n="$(ns "$h")"
    ip netns add "$n"
    mkdir -p "/etc/netns/$n"
    {
        echo "127.0.0.1 localhost"
        for o in "${hosts[@]}"; do echo "${addr[$o]} $o"; done
    } > "/etc/netns/$n/hosts"
    ip -n "$switch" link add "v-$h" type veth peer name eth0 netns "$n"
    ip -n "$switch" link set "v-$h" master br0 up
    ip -n "$n" addr add "${addr[$h]}/24" dev eth0
    ip -n "$n" link set eth0 up
    ip -n "$n" link set lo up
done
# Each arm's robot link (FCI): a cable of its own to the simulator's host, never the
# switch, at the addresses config/compose/ names (docs/deployment.md §Robot link).
for pair in left:1 right:2; do
    arm="${pair%%:*}"; net="${pair##*:}"
    ip -n "$(ns "$arm")" link add robot type veth peer name "robot-$arm" netns "$(ns sim)"
    ip -n "$(ns "$arm")" addr add "10.48.$net.3/29" dev robot
    ip -n "$(ns "$arm")" link set robot up
    ip -n "$(ns sim)" addr add "10.48.$net.2/29" dev "robot-$arm"
    ip -n "$(ns sim)" link set "robot-$arm" up
done

start() { # host, then the dyad arguments
    local h="$1"; shift
    RUST_LOG="${RUST_LOG:-info}" ip netns exec "$(ns "$h")" "$dyad" "$@" >"$dir/$h.out" 2>"$dir/$h.log" </dev/null &
    pids+=($!)
}

start router router --config "$dir/router.json5"
for _ in $(seq 100); do grep -q "router up" "$dir/router.log" 2>/dev/null && break; sleep 0.1; done
grep -q "router up" "$dir/router.log" || { echo "hosts.sh: the router did not start:" >&2; cat "$dir/router.log" >&2; exit 1; }
start coordinator coordinator --config "$dir/coordinator.toml"
start left agent --config "$dir/agent-left.toml"
start right agent --config "$dir/agent-right.toml"
sleep 1
start sim sim --config "$dir/sim.toml" --trace "$dir/trace.csv"
sim_pid="${pids[-1]}"

echo "hosts.sh: a ${duration} s two-Panda run across 5 namespaced hosts (router ${addr[router]})"
echo "  logs:     $dir/<host>.log (stderr), $dir/<host>.out (the summary line)"
echo "  trace:    $dir/trace.csv (the load's deviation every 5 ms of sim time, written at the end)"
echo "  a cut:    ip -n $switch link set v-coordinator down   # … up to restore; v-left, v-right, v-sim"
echo "  a shell:  ip netns exec $(ns coordinator) bash"
wait "$sim_pid" || { echo "hosts.sh: the simulator failed:" >&2; tail -20 "$dir/sim.log" >&2; exit 1; }
# The agents stop once the joint states stopped (idle_timeout, 3 s); the coordinator on
# request, printing its summary.
sleep 4
kill -TERM "${pids[1]}" 2>/dev/null || true
sleep 1
for h in sim left right coordinator; do cat "$dir/$h.out" 2>/dev/null || true; done
