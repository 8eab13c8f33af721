"""The simulated cell's figures: scan time and memory per scenario, anomaly visibility, fakes.

For each scenario, runs `clutterscope sim scan` (a default scene: three passes, references,
the ToF frame) as a user would, and prints its wall time (bar: under 30 s), the child's peak
memory, and the visible anomaly fraction; then the colour difference (CIEDE2000, through the
RGB camera model under the QTH lamp) and the near-infrared spectral angle between the real
and the fake lemon, beside the same angle between two jittered real lemons.

Run: .venv/bin/python benchmarks/bench_sim_scan.py [--out DIR] [--seed N]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from _measure import run_measured

from clutterscope.sim import delta_e, get_material, list_scenarios, spectral_angle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="keep the scans here (default: a temp folder)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cli = str(Path(sys.executable).parent / "clutterscope")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        print(f"{'scenario':<14}{'seconds':>9}{'peak GB':>9}{'visible anomaly':>17}  scan folder")
        for name, _ in list_scenarios():
            folder = root / name
            command = [cli, "sim", "scan", "--scenario", name, "--seed", str(args.seed),
                       "--out", str(folder), "--json"]  # fmt: skip
            seconds, peak, stdout = run_measured(command)
            summary = json.loads(stdout)
            fraction = summary["visible_anomaly_fraction"]
            print(f"{name:<14}{seconds:9.1f}{peak / 1e9:9.2f}{fraction:16.1%}   {folder}")

    lemon = get_material("lemon_peel")
    fake = get_material("fake_lemon")
    rng = np.random.default_rng(0)
    jittered = [lemon.object_reflectance(rng) for _ in range(2)]
    colour = float(delta_e(lemon.reflectance, fake.reflectance))
    angle = spectral_angle(lemon.reflectance, fake.reflectance)
    print(f"real vs fake lemon: delta E 2000 {colour:.2f} (just noticeable ~2.3); NIR"
          f" (700-1000 nm) spectral angle {angle:.3f} rad, two real lemons"
          f" {spectral_angle(*jittered):.3f} rad")  # fmt: skip


if __name__ == "__main__":
    main()
