#!/usr/bin/env python3
"""Check a device kit's results folder (benches/gpu-kit.sh, run.sh): every
step exited 0, each test binary ran tests and all passed, verify passed,
and bench.json is a GPU bench of the paper model with per-kernel times.

    python3 benches/kit-check.py RESULTS [--adapter SUBSTRING]

Exit 0 when all holds; otherwise 1, naming each thing that does not.
"""

import argparse
import json
import pathlib
import re
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=pathlib.Path)
    ap.add_argument("--adapter", help="the bench's device must contain this (case-insensitive)")
    a = ap.parse_args()
    res = a.results
    problems = []

    steps = {}
    try:
        lines = (res / "steps.tsv").read_text().splitlines()
    except OSError as e:
        sys.exit(f"kit-check: {e}")
    for line in lines[1:]:
        name, code, _seconds = line.split("\t")
        steps[name] = int(code)
    for name in ("env", "devices", "verify", "explain", "explain_h100", "bench", "bench_portable", "gpu_ops", "gpu_decoder"):
        if name not in steps:
            problems.append(f"step {name} did not run")
    for name, code in steps.items():
        if code != 0:
            problems.append(f"step {name} exited {code}")

    for f in ("test-gpu-ops.txt", "test-gpu-decoder.txt"):
        try:
            text = (res / f).read_text()
        except OSError as e:
            problems.append(f"{f}: {e}")
            continue
        m = re.search(r"test result: (\w+)\. (\d+) passed; (\d+) failed", text)
        if not m:
            problems.append(f"{f}: no test result line")
        elif m.group(1) != "ok" or int(m.group(3)) != 0 or int(m.group(2)) == 0:
            problems.append(f"{f}: {m.group(0)}")
        if "SKIPPED" in text or "SKIPPED" in (res / (f + ".err")).read_text():
            problems.append(f"{f}: a test was skipped")

    try:
        verify = json.loads((res / "verify.json").read_text())
        if verify.get("pass") is not True:
            problems.append("verify did not pass")
    except (OSError, ValueError) as e:
        problems.append(f"verify.json: {e}")

    try:
        bench = json.loads((res / "bench.json").read_text())
        device = str(bench.get("device", ""))
        if device.startswith("cpu"):
            problems.append(f"bench.json ran on {device!r}, not a GPU")
        if a.adapter and a.adapter.lower() not in device.lower():
            problems.append(f"bench.json ran on {device!r}, not {a.adapter!r}")
        if not isinstance(bench.get("median_ms"), (int, float)) or not bench["median_ms"] > 0:
            problems.append("bench.json has no positive median_ms")
        kernels = bench.get("kernels")
        if not kernels:
            problems.append("bench.json has no per-kernel times")
        print(f"kit-check: bench on {device}: median {bench.get('median_ms')} ms over {bench.get('steps')} steps")
    except (OSError, ValueError) as e:
        problems.append(f"bench.json: {e}")

    try:
        portable = json.loads((res / "bench-portable.json").read_text())
        if bench.get("median_ms") and portable.get("median_ms"):
            print(
                f"kit-check: bench (the adapter's own plan: discrete on a discrete GPU) / "
                f"bench_portable (AUTOGRASP_GPU_PLAN=portable), same machine: "
                f"{bench['median_ms'] / portable['median_ms']:.2f}x "
                f"({bench['median_ms']:.3f} / {portable['median_ms']:.3f} ms)"
            )
    except (OSError, ValueError, NameError) as e:
        problems.append(f"bench-portable.json: {e}")

    for p in problems:
        print(f"kit-check: {p}", file=sys.stderr)
    if problems:
        sys.exit(1)
    print(f"kit-check: {res}: every step passed")


if __name__ == "__main__":
    main()
