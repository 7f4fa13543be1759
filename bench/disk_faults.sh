#!/usr/bin/env bash
# Disk faults under a running demo pipeline (issue 23: a full or slow disk
# never takes down the arm or the loop). Runs pipelines/demo.toml with its
# run folder on a filesystem of its own, made for the fault, and prints what
# the run did as one JSON object.
#
#   sudo bench/disk_faults.sh BIN_DIR OUT_DIR SCENARIO [supervisor start args...]
#
#   BIN_DIR   a folder with the release binaries (target/release of a build);
#             the supervisor finds its stages beside itself
#   OUT_DIR   where the results go (made if missing):
#               <scenario>-run/               the run folder, without rf.bin
#               <scenario>-supervisor.stdout  and .stderr
#               <scenario>-verify.log         (slow) the throttle check's dd
#               <scenario>-summary.json       what is also printed at the end
#   SCENARIO  full | slow | none (none: the same filesystem as slow, not
#             throttled; the reference the faults are read against)
#   the rest  passed to `supervisor start` as given, e.g.
#             --set run.duration_s=10 --set tracking.enabled=false
#
# Environment:
#   PIPELINE       the pipeline file (default: pipelines/demo.toml of the
#                  repository holding this script; give the baseline's own
#                  file when BIN_DIR is an older build)
#   PIPELINE_LOCK  a lock file taken (flock) around the fault and the run, so
#                  that pipelines of other users of the machine do not share
#                  its CPUs and disk; unset: no lock, a warning
#   IMG_DIR        where the filesystem image goes (default /var/tmp)
#   FULL_MB        full: the filesystem's size, MiB (default 400)
#   SLOW_BPS       slow: the write rate of the device, bytes/s (default 31457280, 30 MiB/s)
#   SLOW_DIRTY_MB  slow: dirty page cache the device may hold, MiB (default 256)
#   VERIFY_MB      slow: MiB the throttle check writes (default 800; 0: no check)
#
# full: a FULL_MB ext4 filesystem on a loop device. The demo records about
#   120 MB/s (1.44 MB frames at 85 Hz, 2.4 GB in 20 s), so the recording
#   fills it within the first seconds; everything else the run writes
#   (robot.csv, events.jsonl, logs, csv files) then meets ENOSPC too.
#
# slow: a sparse 40 GB image (more than the 2.4 GB the demo writes), ext4 on
#   a loop device, whose writes are throttled to SLOW_BPS by a cgroup-v1
#   blkio rule in the root cgroup (blkio.throttle.write_bps_device). That
#   rule alone slows the device but not the writers: it holds the bios, not
#   the process, and a buffered writer is only made to wait when dirty
#   memory reaches the kernel's dirty limits, which are 10-20 % of memory
#   (gigabytes: on a 24 GB machine a 3 GB buffered dd went at 257 MB/s with
#   the rule at 30 MiB/s, and the demo's 2.4 GB would fit in the cache
#   without a stall). So the loop device's own backing-device limits are
#   set too: strict_limit (the device is throttled on its own share, as for
#   FUSE, whatever the global dirty total) and max_bytes = SLOW_DIRTY_MB.
#   Every writer to the filesystem then waits in balance_dirty_pages once
#   the device holds SLOW_DIRTY_MB unwritten, and writes at SLOW_BPS after
#   that; nothing else on the machine is affected (the global vm.dirty_*
#   settings are only lowered, and restored, on a kernel without
#   strict_limit). 30 MiB/s is a quarter of the demo's 120 MB/s: after the
#   first ~2.5 s (256 MiB dirty at +90 MB/s) the recording can go on at a
#   quarter of the frame rate, so the scanner meets writeback stalls for
#   the rest of the run, as it would with a disk that degrades or a
#   neighbour that saturates it. The loop device uses direct I/O on its
#   backing file, so its writes are not cached a second time.
#   Before the run, a dd of VERIFY_MB checks that buffered writes to the
#   mounted filesystem really slow to about SLOW_BPS (refused otherwise).
#
# Everything is undone on exit, failure or interruption included: the
# throttle rule, the device limits (or the vm settings), the run's leftover
# processes and shared memory, the mount, the loop device and the image.
# Needs root (mount, losetup, cgroup and sysfs writes), python3, and the
# kernel's loop, ext4 and blkio throttling.

set -euo pipefail

usage() {
    sed -n '/^#   sudo/,/^#             --set/p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}
[ $# -ge 3 ] || usage
BIN_DIR=$(realpath "$1")
OUT_DIR=$2
SCENARIO=$3
shift 3
case "$SCENARIO" in full | slow | none) ;; *) usage ;; esac
[ "$(id -u)" -eq 0 ] || { echo "disk_faults: must run as root" >&2; exit 2; }
[ -x "$BIN_DIR/supervisor" ] || { echo "disk_faults: no supervisor in $BIN_DIR" >&2; exit 2; }
command -v python3 >/dev/null || { echo "disk_faults: needs python3" >&2; exit 2; }

REPO=$(cd "$(dirname "$0")/.." && pwd)
PIPELINE=$(realpath "${PIPELINE:-$REPO/pipelines/demo.toml}")
IMG_DIR=${IMG_DIR:-/var/tmp}
FULL_MB=${FULL_MB:-400}
SLOW_BPS=${SLOW_BPS:-31457280}
SLOW_DIRTY_MB=${SLOW_DIRTY_MB:-256}
VERIFY_MB=${VERIFY_MB:-800}
BLKIO=/sys/fs/cgroup/blkio/blkio.throttle.write_bps_device

mkdir -p "$OUT_DIR"
OUT_DIR=$(realpath "$OUT_DIR")
RESULT="$OUT_DIR/$SCENARIO-run"
[ ! -e "$RESULT" ] || { echo "disk_faults: $RESULT exists; give another OUT_DIR" >&2; exit 2; }
STDOUT="$OUT_DIR/$SCENARIO-supervisor.stdout"
STDERR="$OUT_DIR/$SCENARIO-supervisor.stderr"
SUMMARY="$OUT_DIR/$SCENARIO-summary.json"
VERIFY_LOG="$OUT_DIR/$SCENARIO-verify.log"

say() { echo "disk_faults: $*" >&2; }

if [ -n "${PIPELINE_LOCK:-}" ]; then
    exec 9>>"$PIPELINE_LOCK"
    say "waiting for $PIPELINE_LOCK"
    flock 9
else
    say "warning: PIPELINE_LOCK unset, other pipelines on this machine may run beside this one"
fi

IMG= DEV= MNT= DEVNUM= BDI= SPID= RUN_PREFIX=
THROTTLED=0 BDI_SAVED= VM_SAVED=
CLEANED=0

# Processes of this run: BIN_DIR's executables whose command line names
# the run folder in our mount.
run_pids() {
    [ -n "$MNT" ] || return 0
    local p exe
    for p in /proc/[0-9]*; do
        exe=$(readlink "$p/exe" 2>/dev/null) || continue
        case "$exe" in "$BIN_DIR"/*) ;; *) continue ;; esac
        tr '\0' ' ' <"$p/cmdline" 2>/dev/null | grep -qF -- "$MNT/run" && echo "${p#/proc/}"
    done
    return 0
}

leftover_shm() {
    [ -n "$RUN_PREFIX" ] || return 0
    find /dev/shm -maxdepth 1 -name "$RUN_PREFIX*" 2>/dev/null
    find "${TMPDIR:-/tmp}/tandem-iox" -maxdepth 1 -name "$RUN_PREFIX*" 2>/dev/null
    return 0
}

cleanup() {
    [ "$CLEANED" -eq 0 ] || return 0
    CLEANED=1
    set +e
    if [ -n "$SPID" ] && kill -0 "$SPID" 2>/dev/null; then
        say "stopping the supervisor (pid $SPID)"
        kill -TERM "$SPID"
        for _ in $(seq 50); do kill -0 "$SPID" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$SPID" 2>/dev/null
    fi
    local pids
    pids=$(run_pids)
    if [ -n "$pids" ]; then
        say "ending processes of the run left behind: $pids"
        for p in $pids; do kill -TERM "$p" 2>/dev/null; done
        sleep 1
        for p in $(run_pids); do kill -KILL "$p" 2>/dev/null; done
    fi
    local shm
    shm=$(leftover_shm)
    [ -z "$shm" ] || { say "removing the run's shared memory left behind: $shm"; rm -rf $shm; }
    # The throttle off first, so that unmounting does not wait for the
    # remaining writeback at the throttled rate.
    if [ "$THROTTLED" -eq 1 ]; then
        echo "$DEVNUM 0" >"$BLKIO"
        THROTTLED=0
    fi
    if [ -n "$BDI_SAVED" ]; then
        # max_ratio_fine restores max_bytes too (the kernel keeps one limit).
        set -- $BDI_SAVED
        echo "$1" >"$BDI/strict_limit"
        echo "$2" >"$BDI/max_ratio_fine"
        BDI_SAVED=
    fi
    if [ -n "$VM_SAVED" ]; then
        set -- $VM_SAVED
        # A ratio written restores ratio mode; a non-zero bytes value then wins.
        echo "$2" >/proc/sys/vm/dirty_ratio
        echo "$4" >/proc/sys/vm/dirty_background_ratio
        [ "$1" -eq 0 ] || echo "$1" >/proc/sys/vm/dirty_bytes
        [ "$3" -eq 0 ] || echo "$3" >/proc/sys/vm/dirty_background_bytes
        VM_SAVED=
    fi
    if [ -n "$MNT" ] && mountpoint -q "$MNT"; then
        for _ in 1 2 3 4 5; do umount "$MNT" && break; sleep 1; done
        mountpoint -q "$MNT" && { say "$MNT busy, detaching it lazily"; umount -l "$MNT"; }
    fi
    [ -z "$MNT" ] || rmdir "$MNT" 2>/dev/null
    [ -z "$DEV" ] || losetup -d "$DEV"
    [ -z "$IMG" ] || rm -f "$IMG"
    return 0
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# The filesystem.
IMG=$(mktemp "$IMG_DIR/tandem-disk-faults-$SCENARIO.XXXXXX")
if [ "$SCENARIO" = full ]; then
    truncate -s "${FULL_MB}M" "$IMG"
else
    truncate -s 40G "$IMG"
fi
mkfs.ext4 -q -F "$IMG"
DEV=$(losetup -f --show --direct-io=on "$IMG")
DEVNUM=$(lsblk -dno MAJ:MIN "$DEV" | tr -d ' ')
MNT=$(mktemp -d /tmp/tandem-disk-faults-mnt.XXXXXX)
mount "$DEV" "$MNT"
say "$SCENARIO: $DEV ($DEVNUM) on $MNT, image $IMG"

# The slow device.
VERIFY_JSON=null
if [ "$SCENARIO" = slow ]; then
    [ -w "$BLKIO" ] || { say "no cgroup-v1 blkio throttling ($BLKIO)"; exit 3; }
    echo "$DEVNUM $SLOW_BPS" >"$BLKIO"
    THROTTLED=1
    BDI=/sys/class/bdi/$DEVNUM
    dirty=$((SLOW_DIRTY_MB << 20))
    if [ -w "$BDI/strict_limit" ] && [ -w "$BDI/max_bytes" ] && [ -r "$BDI/max_ratio_fine" ]; then
        BDI_SAVED="$(cat "$BDI/strict_limit") $(cat "$BDI/max_ratio_fine")"
        echo 1 >"$BDI/strict_limit"
        echo "$dirty" >"$BDI/max_bytes"
        HOW="blkio write_bps_device $DEVNUM $SLOW_BPS; bdi strict_limit=1 max_bytes=$dirty"
    else
        VM_SAVED="$(cat /proc/sys/vm/dirty_bytes) $(cat /proc/sys/vm/dirty_ratio) $(cat /proc/sys/vm/dirty_background_bytes) $(cat /proc/sys/vm/dirty_background_ratio)"
        echo "$dirty" >/proc/sys/vm/dirty_bytes
        echo $((dirty / 2)) >/proc/sys/vm/dirty_background_bytes
        HOW="blkio write_bps_device $DEVNUM $SLOW_BPS; vm.dirty_bytes=$dirty dirty_background_bytes=$((dirty / 2)) (no bdi strict_limit)"
    fi
    say "slow: $HOW"
    if [ "$VERIFY_MB" -gt 0 ]; then
        say "checking the throttle: dd of $VERIFY_MB MiB"
        dd if=/dev/zero of="$MNT/verify" bs=1M count="$VERIFY_MB" status=progress 2>&1 | tr '\r' '\n' >"$VERIFY_LOG"
        grep -E '^(Dirty|Writeback):' /proc/meminfo >>"$VERIFY_LOG"
        rm -f "$MNT/verify"
        sync -f "$MNT"
        # The overall rate, and the rate after the dirty allowance filled
        # (from the progress line at 5 s, or the first, to the last).
        VERIFY_JSON=$(python3 - "$VERIFY_LOG" "$SLOW_BPS" <<'EOF'
import json, re, sys
pts = [(float(m.group(2)), int(m.group(1))) for m in
       (re.match(r"(\d+) bytes .* copied, ([\d.]+) s", l) for l in open(sys.argv[1])) if m]
out = {"mib": None, "overall_mb_s": None, "steady_mb_s": None, "limit_mb_s": int(sys.argv[2]) / 1e6}
if pts:
    t, b = pts[-1]
    out["mib"], out["overall_mb_s"] = b / 2**20, b / t / 1e6 if t else None
    start = next((p for p in pts if p[0] >= 5.0), pts[0])
    if t > start[0]:
        out["steady_mb_s"] = (b - start[1]) / (t - start[0]) / 1e6
print(json.dumps(out))
EOF
)
        say "throttle check: $VERIFY_JSON"
        steady=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["steady_mb_s"] or 0)' "$VERIFY_JSON")
        if python3 -c 'import sys; sys.exit(0 if float(sys.argv[1]) <= 2 * int(sys.argv[2]) / 1e6 else 1)' "$steady" "$SLOW_BPS"; then :; else
            say "the throttle does not hold buffered writes back ($steady MB/s against $SLOW_BPS B/s); see $VERIFY_LOG"
            exit 3
        fi
    fi
elif [ "$SCENARIO" = full ]; then
    HOW="ext4 of ${FULL_MB} MiB"
else
    HOW="ext4 of 40 GiB, not throttled"
fi

# The run.
say "running $(basename "$PIPELINE") with $BIN_DIR/supervisor $*"
t0=$(date +%s.%N)
STARTED=$(date -u +%FT%TZ)
LOAD0=$(cut -d' ' -f1-3 /proc/loadavg)
set +e
"$BIN_DIR/supervisor" start "$PIPELINE" --out "$MNT/run" --quiet "$@" >"$STDOUT" 2>"$STDERR" 9>&- &
SPID=$!
RUN_PREFIX=td$(printf '%x' "$SPID")
wait "$SPID"
RC=$?
set -e
SPID=
t1=$(date +%s.%N)
LOAD1=$(cut -d' ' -f1-3 /proc/loadavg)
prefix=$(sed -n 's/^iox_prefix *= *"\(.*\)"/\1/p' "$MNT/run/pipeline.toml" 2>/dev/null | head -1)
[ -z "$prefix" ] || RUN_PREFIX=$prefix
say "supervisor exited with $RC after $(python3 -c "print(round($t1 - $t0, 1))") s"

# Left behind by the run (then cleaned up by us).
sleep 0.5
LEFT_PIDS=$(run_pids | tr '\n' ' ')
LEFT_SHM=$(leftover_shm | wc -l)
read -r FS_USED FS_AVAIL < <(df -B1 --output=used,avail "$MNT" | tail -1)
RF_BYTES=$(stat -c %s "$MNT/run/rf.bin" 2>/dev/null || echo null)

mkdir -p "$RESULT"
tar -C "$MNT/run" --exclude=./rf.bin --exclude=./control.sock -cf - . | tar -C "$RESULT" -xf -

python3 - "$RESULT" "$STDERR" "$SUMMARY" <<EOF
import glob, json, os, re, sys
null, true, false = None, True, False
run, stderr_path, summary_path = sys.argv[1:4]

def load(name):
    try:
        with open(os.path.join(run, name)) as f:
            return json.load(f)
    except Exception as e:
        return None

def get(d, *path):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d

rep = load("report.json")
acq = load("acquire-summary.json")

s = {
    "scenario": "$SCENARIO",
    "started_utc": "$STARTED",
    "cpu": "$(sed -n 's/^model name[[:space:]]*: //p' /proc/cpuinfo | head -1) x $(nproc)",
    "loadavg_before_after": ["$LOAD0", "$LOAD1"],
    "bin_dir": "$BIN_DIR",
    "pipeline": "$PIPELINE",
    "args": $(python3 -c 'import json,sys; print(json.dumps(sys.argv[1:]))' "$@"),
    "device": "$HOW",
    "throttle_check": $VERIFY_JSON,
    "supervisor_exit": $RC,
    "wall_s": round($t1 - $t0, 2),
    "fs_used_bytes": $FS_USED, "fs_avail_bytes": $FS_AVAIL,
    "rf_bin_bytes": $RF_BYTES,
    "left_behind": {"processes": "$LEFT_PIDS".split(), "shm_files": $LEFT_SHM},
    "report_json": rep is not None,
}
r = {}
for k in ["outcome", "frames_planned", "frames_acquired", "frames_dropped", "frames_late", "frames_not_reached",
          "frames_processed", "processed_fraction", "in_fov_fraction", "volume_rate_hz", "stage_hangs",
          "stage_stalls", "stage_starved", "leftover_shm_files"]:
    r[k] = get(rep, k)
r["loop_latency_ms"] = get(rep, "loop_latency_ms")
r["residual_mm"] = {ax: get(rep, "residual_mm", ax) for ax in ["lateral", "elevational", "axial", "norm"]}
r["residual_mm"]["frames_moving"] = get(rep, "residual_mm", "frames_moving")
r["estimate_error_mm"] = get(rep, "estimate_error_mm")
r["safety"] = {k: get(rep, "safety", k) for k in ["estops", "power_cuts", "robot_kills", "controller_gone",
              "samples_outside_workspace", "samples_over_speed", "longest_estop_to_rest_ms"]}
r["arm_within_limits"] = get(rep, "arm", "within_limits")
r["stage_restarts"] = get(rep, "stage_restarts")
r["stage_exit_codes"] = get(rep, "stage_exit_codes")
r["commands"] = get(rep, "commands")
r["events"] = get(rep, "events")
r["longest_heartbeat_gap_ms"] = get(rep, "longest_heartbeat_gap_ms")
# Keys a newer build may add about the disk (anything mentioning it).
r["disk_keys"] = {k: v for k, v in (rep or {}).items() if re.search(r"disk|record|storage|write", k)}
s["report"] = r

s["acquire"] = {
    "frames_planned": get(acq, "frames_planned"),
    "frames_acquired": get(acq, "frames_acquired"),
    "frames_skipped": get(acq, "frames_skipped"),
    "frames_late": get(acq, "frames_late"),
    "stopped_early": get(acq, "stopped_early"),
    "synth_ms": get(acq, "synth_ms"),
    "recording": get(acq, "recording"),
} if acq is not None else None

def lines(path):
    try:
        with open(path, errors="replace") as f:
            return f.read().splitlines()
    except Exception:
        return None

sim = lines(os.path.join(run, "logs", "robot-sim.log"))
m = None
for l in reversed(sim or []):
    m = re.search(r"stopped after (\d+) ticks \((\d+) late", l)
    if m:
        break
s["robot_sim"] = {"ticks": int(m.group(1)) if m else None, "late_ticks": int(m.group(2)) if m else None,
                  "last_line": (sim or [None])[-1] if sim else None}

ev = lines(os.path.join(run, "events.jsonl"))
if ev is None:
    s["events_jsonl"] = None
else:
    ok, causes, levels = 0, {}, {}
    for l in ev:
        try:
            e = json.loads(l)
            ok += 1
            c = e.get("cause", "?") if isinstance(e, dict) else "?"
            v = e.get("level", "?") if isinstance(e, dict) else "?"
            causes[c] = causes.get(c, 0) + 1
            levels[v] = levels.get(v, 0) + 1
        except Exception:
            pass
    s["events_jsonl"] = {"lines": len(ev), "parsed": ok, "by_cause": causes, "by_level": levels}
# Rows of the per-frame files against the scanner's own count (rows lost to a
# failed write show as fewer).
def rows(name):
    l = lines(os.path.join(run, name))
    return None if l is None else max(len(l) - 1, 0)
s["csv_rows"] = {n: rows(n) for n in ["acquire-frames.csv", "rf-index.csv", "frames.csv", "register-estimates.csv", "robot-commands.csv", "robot.csv"]}

nospace, cannot = {}, {}
for p in sorted(glob.glob(os.path.join(run, "logs", "*.log"))) + [stderr_path]:
    ls = lines(p) or []
    hits = [l for l in ls if "No space left" in l or "ENOSPC" in l]
    if hits:
        nospace[os.path.basename(p)] = {"lines": len(hits), "first": hits[0][:300]}
    hits = [l for l in ls if "cannot write" in l]
    if hits:
        cannot[os.path.basename(p)] = {"lines": len(hits), "first": hits[0][:300]}
s["no_space_lines"] = nospace
s["cannot_write_lines"] = cannot
err = lines(stderr_path) or []
s["supervisor_stderr_tail"] = err[-5:]

with open(summary_path, "w") as f:
    json.dump(s, f, indent=1)
print(json.dumps(s, indent=1))
EOF
