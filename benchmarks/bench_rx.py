"""RX speed: clutterscope's `rx` beside spectral.rx (SPy) on one seeded cube, in one run.

Prints, for a 1000 x 640 x 273 float32 cube (the issue's bar: at least 3x SPy):
- the wall time of fit + score, best of --repeat, and SPy's, and their ratio;
- the machine's matrix-multiply limit: RX needs two B x B x N products' worth of arithmetic
  at least (the covariance and the triangular whitening are half a product each), timed at
  the float32 GEMM rate measured here on large square matrices;
- the CLI path (`clutterscope detect cube.npy`: load, score, write) and its peak memory;
- the agreement of the scores with SPy's and with the float64 textbook formula.

Run: .venv/bin/python benchmarks/bench_rx.py [--lines 1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import spectral
from _measure import run_measured

from clutterscope.detectors import RXDetector, Scene


def best_of(repeat: int, action) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeat):
        started = time.perf_counter()
        result = action()
        best = min(best, time.perf_counter() - started)
    return best, result


def gemm_rate(size: int = 4096, repeat: int = 3) -> float:
    """Float32 GEMM rate in FLOP/s on square matrices, best of `repeat`."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    a @ b  # warm up the BLAS threads
    seconds, _ = best_of(repeat, lambda: a @ b)
    return 2.0 * size**3 / seconds


def float64_reference_error(cube: np.ndarray, scores: np.ndarray, sample: int = 20000) -> float:
    """Max |ours - textbook float64| / max textbook, the statistics over every pixel."""
    pixels = cube.reshape(-1, cube.shape[2])
    mean = np.zeros(cube.shape[2])
    gram = np.zeros((cube.shape[2],) * 2)
    for start in range(0, len(pixels), 65536):
        block = pixels[start : start + 65536].astype(np.float64)
        mean += block.sum(axis=0)
    mean /= len(pixels)
    for start in range(0, len(pixels), 65536):
        block = pixels[start : start + 65536].astype(np.float64) - mean
        gram += block.T @ block
    inverse = np.linalg.inv(gram / len(pixels))
    rows = np.random.default_rng(1).choice(len(pixels), size=sample, replace=False)
    centred = pixels[rows].astype(np.float64) - mean
    reference = np.einsum("ij,jk,ik->i", centred, inverse, centred)
    ours = scores.reshape(-1)[rows]
    return float(np.max(np.abs(ours - reference)) / reference.max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=1000)
    parser.add_argument("--pixels", type=int, default=640)
    parser.add_argument("--bands", type=int, default=273)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-cli", action="store_true")
    args = parser.parse_args()

    shape = (args.lines, args.pixels, args.bands)
    cube = np.random.default_rng(2024).standard_normal(shape, dtype=np.float32)
    wavelengths = np.linspace(400, 1000, args.bands)
    scene = Scene(cube=cube, wavelengths=wavelengths, valid=np.ones(shape[:2], bool))
    n_pixels = args.lines * args.pixels
    print(f"cube {shape} float32, {cube.nbytes / 1e9:.2f} GB, {os.cpu_count()} cores")

    ours_s, ours = best_of(args.repeat, lambda: RXDetector().fit(scene).score(scene))
    fit_s, detector = best_of(args.repeat, lambda: RXDetector().fit(scene))
    spy_s, spy = best_of(max(1, args.repeat - 1), lambda: spectral.rx(cube))
    rate = gemm_rate()
    minimal_flops = 2.0 * args.bands**2 * n_pixels  # two half products
    limit_s = minimal_flops / rate

    precision = f"{detector.dtype_.__name__} products, condition {detector.condition_number_:.3g}"
    print(f"clutterscope rx   {ours_s:7.3f} s  (fit {fit_s:.3f} s, score {ours_s - fit_s:.3f} s,"
          f" {precision})")  # fmt: skip
    print(f"spectral.rx       {spy_s:7.3f} s")
    print(f"speed-up vs SPy   {spy_s / ours_s:7.2f} x   (bar: >= 3 x)")
    print(f"GEMM rate         {rate / 1e9:7.1f} GFLOP/s (float32, 4096^3)")
    print(f"matmul limit      {limit_s:7.3f} s   (2 x B^2 x N = {minimal_flops / 1e9:.1f} GFLOP)")
    print(f"distance to limit {ours_s / limit_s:7.2f} x the limit")
    print(f"max |ours - SPy| / max SPy          {np.max(np.abs(ours - spy)) / spy.max():.2e}")
    print(f"max |ours - float64| / max float64  {float64_reference_error(cube, ours):.2e}")

    if args.skip_cli:
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cube.npy"
        np.save(path, cube)
        command = [str(Path(sys.executable).parent / "clutterscope"), "detect", str(path),
                   "--json", "--out", str(Path(tmp) / "out")]  # fmt: skip
        cli_s, peak, stdout = run_measured(command)
        result = json.loads(stdout)
        cube_bytes = path.stat().st_size
    print(f"CLI detect        {cli_s:7.3f} s wall (process start, load, fit+score "
          f"{result['seconds']:.3f} s, write scores + heatmap)")  # fmt: skip
    print(f"CLI vs SPy        {spy_s / cli_s:7.2f} x faster, whole command against SPy's scoring")
    print(
        f"CLI peak RSS      {peak / 1e9:7.2f} GB = {peak / cube_bytes:.2f} x the cube "
        "(the memory-mapped cube's pages count in RSS)"
    )


if __name__ == "__main__":
    main()
