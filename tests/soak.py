#!/usr/bin/env python3
"""Soak test: run `opr up` for a fixed time and sample every process's RSS once a minute.

    python3 tests/soak.py --minutes 30 --opr target/release/opr --out soak.csv

Prints one line per sample and, at the end, each process's RSS growth between the first sample
after warm-up (minute 2) and the last, as a percentage. The run uses a small replay capacity so the
store is full early and later growth means a leak, not a filling table.
"""
import argparse, csv, os, signal, subprocess, sys, time

def procs_of(run_dir):
    cfg = os.path.join(run_dir, "config.toml")
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if cfg in cmd:
            parts = cmd.split()
            name = parts[1] + (("-" + parts[parts.index("--index") + 1]) if "--index" in parts else "")
            try:
                rss = [l for l in open(f"/proc/{pid}/status") if l.startswith("VmRSS:")][0].split()[1]
                out[name] = int(rss) / 1024.0
            except (OSError, IndexError):
                pass
    return out

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30)
    ap.add_argument("--opr", default="target/release/opr")
    ap.add_argument("--out", default="soak.csv")
    ap.add_argument("--run-dir", default="/tmp/opr-soak/soak")
    a = ap.parse_args()
    budget = 10**12
    child = subprocess.Popen([a.opr, "up", "deploy/cartpole.toml", "--quiet", "--run-dir", a.run_dir,
                              "--set", "learner.solve_return=0", "--set", f"learner.max_env_steps={budget}",
                              "--set", "replay.capacity=500"], stdout=subprocess.DEVNULL)
    rows, t0 = [], time.time()
    try:
        while time.time() - t0 < a.minutes * 60:
            time.sleep(60 if a.minutes >= 2 else 5)
            sample = procs_of(a.run_dir)
            minute = (time.time() - t0) / 60
            rows.append((minute, sample))
            print(f"{minute:6.1f} min  " + "  ".join(f"{k} {v:.1f} MiB" for k, v in sorted(sample.items())), flush=True)
    finally:
        child.send_signal(signal.SIGINT)
        child.wait(timeout=30)
    names = sorted({k for _, s in rows for k in s})
    with open(a.out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["minute"] + names)
        for m, s in rows:
            w.writerow([f"{m:.2f}"] + [f"{s.get(n, 0):.2f}" for n in names])
    base = rows[1][1] if len(rows) > 2 else rows[0][1]
    last = rows[-1][1]
    worst = 0.0
    for n in names:
        if n in base and n in last:
            g = 100.0 * (last[n] - base[n]) / base[n]
            worst = max(worst, g)
            print(f"{n}: {base[n]:.1f} -> {last[n]:.1f} MiB ({g:+.1f}%)")
    print(f"worst growth after warm-up: {worst:+.1f}%")

if __name__ == "__main__":
    sys.exit(main())
