#!/usr/bin/env python3
"""Detection latency and time to recover from lost workers, measured on a real `hyworld launch`.

    python3 ops/bench/recovery.py [--kills 5] [--signal KILL|STOP] [--bin target/release/hyworld]

Launches configs/tiny-cpu-4w.toml (4 worker processes) in a temp dir, and `--kills` times: waits
for some progress, sends the signal to a random rank, and measures from the signal to
  detected  — the coordinator bumps the generation (`hyworld status`);
  restarted — the new generation has formed and its workers start training
              (`generation_started_at_s` on the coordinator's clock);
  regained  — rank 0 reports the step it had reached before the loss (the work lost to the
              rollback to the last checkpoint is redone).
Prints one JSON line per kill and a summary line; exits non-zero if the job does not finish.
"""
import argparse, json, os, random, signal, statistics, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def status(binary, url):
    """`url` is "COORDINATOR TOKEN" as launch.json gives them."""
    coordinator, token = url.split(" ", 1)
    out = subprocess.run([binary, "status", "--coordinator", coordinator, "--token", token, "--json"],
                         capture_output=True, text=True)
    return json.loads(out.stdout) if out.returncode == 0 else None


def wait_for(pred, what, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    sys.exit(f"timed out waiting for {what}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--signal", default="KILL", choices=["KILL", "STOP"])
    ap.add_argument("--bin", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")), "release", "hyworld"))
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    sig = getattr(signal, "SIG" + args.signal)
    with tempfile.TemporaryDirectory() as tmp:
        steps = 40 * (args.kills + 1)
        sets = [f"job.run_dir={tmp}/runs", f"checkpoint.url={tmp}/ckpt", f"data.url={tmp}/data/tokens",
                f"data.raw_url={tmp}/data/raw", f"train.steps={steps}", "checkpoint.every_steps=10",
                f"cluster.max_restarts={args.kills + 1}"]
        cmd = [args.bin, "launch", os.path.join(ROOT, "configs/tiny-cpu-4w.toml")] + sum((["--set", s] for s in sets), [])
        launch = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        launch_file = f"{tmp}/runs/tiny-cpu-4w/launch.json"
        launched = wait_for(lambda: os.path.exists(launch_file) and json.load(open(launch_file)), "launch.json")
        url = f'{launched["coordinator"]} {launched["token"]}'
        results = []
        for k in range(args.kills):
            target = 20 + 40 * k + rng.randrange(15)
            s = wait_for(lambda: (lambda s: s if s and s["phase"] == "RUNNING" and s["step"] >= target else None)(status(args.bin, url)), f"step {target}")
            rank = rng.randrange(4)
            pid, gen, before_step, t_kill_coord = s["ranks"][rank]["pid"], s["generation"], s["step"], s["uptime_s"]
            t0 = time.monotonic()
            os.kill(pid, sig)
            wait_for(lambda: (lambda s: s and s["generation"] > gen)(status(args.bin, url)), "detection", 30)
            detected = time.monotonic() - t0
            s = wait_for(lambda: (lambda s: s if s and len(s["generation_started_at_s"]) > gen + 1 else None)(status(args.bin, url)), "restart")
            restarted = s["generation_started_at_s"][gen + 1] - t_kill_coord
            s = wait_for(lambda: (lambda s: s if s and s["generation"] == gen + 1 and s["step"] >= before_step else None)(status(args.bin, url)), "regained step")
            regained = time.monotonic() - t0
            lost = s["lost"][-1]
            r = {"kill": k + 1, "signal": args.signal, "rank": rank, "at_step": before_step,
                 "resumed_from": s["message"].split("resumes from ")[-1] if "resumes from" in s["message"] else "step 0",
                 "detected_s": round(detected, 3), "restarted_s": round(restarted, 3), "regained_s": round(regained, 3),
                 "reason": lost["reason"]}
            results.append(r)
            print(json.dumps(r), flush=True)
        out, _ = launch.communicate(timeout=600)
        if launch.returncode != 0:
            sys.exit(f"the launch failed:\n{out}")
        summary = {key: {"median": round(statistics.median(r[key] for r in results), 3), "max": max(r[key] for r in results)}
                   for key in ["detected_s", "restarted_s", "regained_s"]}
        summary["kills"] = len(results)
        summary["job"] = out.strip().splitlines()[0]
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
