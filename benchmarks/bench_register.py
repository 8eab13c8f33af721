"""Registration figures: accuracy of both modes on the simulated cell, and paper-scale speed.

(a) The bar table: median and 95th-percentile reprojection error (px, over every valid ToF
    pixel, objects included, against the simulator's ground truth) of the default geometric
    mode and of the paper's homography mode, for every scenario at seeds 0-3. Scans are
    written with ``write_scan`` (nominal poses with seeded calibration errors) into a cache
    folder and reused.
(b) Paper scale: three passes of 4,000 lines x 640 px x 273 bands (uint16) onto a
    2048 x 1536 ToF frame. The scene is synthesised quickly (procedural texture on a table
    with smooth mounds up to 8 cm, three smooth endmember spectra, the sim's wavelengths),
    but its geometry metadata (cameras.json, nominal poses with calibration errors, true
    tof_uv) are exactly as a scan folder has them. Registration runs in a child process
    whose stage timings and peak RSS (VmHWM) are printed. Bars: under 30 s, under 8 GB.

Run: .venv/bin/python benchmarks/bench_register.py [--scans DIR] [--skip-table]
     [--skip-paper] [--seeds 0 1 2 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _measure import run_measured

from clutterscope.sim import CAMERA_WAVELENGTHS, list_scenarios, look_down_pose, write_scan

# Paper-scale geometry.
TOF_W, TOF_H, TOF_F = 2048, 1536, 2048.0  # 0.34 mm pixels at 0.7 m
LINES, SAMPLES, BANDS = 4000, 640, 273
LINE_F, LINE_CX, LINE_PERIOD = 1723.0, 319.5, 0.060
STEP = 0.000125  # m per line: 4,000 lines over 0.5 m
TOF_POS = (0.40, -0.06, 0.70)


# --- (a) the bar table --------------------------------------------------------------------


def bar_table(scans: Path, seeds: list[int]) -> list[dict[str, Any]]:
    from clutterscope.perception import register_scan

    rows = []
    for name, _ in list_scenarios():
        for seed in seeds:
            folder = scans / f"{name}_{seed}"
            if not (folder / "cameras.json").is_file():
                print(f"writing scan {folder} ...", file=sys.stderr)
                write_scan(name, folder, seed=seed)
            row: dict[str, Any] = {"scenario": name, "seed": seed}
            for mode in ("geometric", "homography"):
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    started = time.perf_counter()
                    reg = register_scan(folder, mode=mode)  # type: ignore[arg-type]
                    seconds = time.perf_counter() - started
                err = reg.record["reprojection_error_px"]
                row[mode] = {
                    "median": err["median"],
                    "p95": err["p95"],
                    "objects_p95": err.get("objects", {}).get("p95"),
                    "valid": reg.record["valid_fraction"],
                    "fallbacks": sum(
                        not p.get("used_features", True) for p in reg.record["passes"]
                    ),
                    "warnings": len(caught),
                    "seconds": round(seconds, 1),
                }
            rows.append(row)
            g, h = row["geometric"], row["homography"]
            print(
                f"{name:<13} {seed:>4}  geometric {g['median']:6.3f} {g['p95']:6.3f} "
                f"(obj p95 {g['objects_p95']:.3f}, fallbacks {g['fallbacks']}, {g['seconds']} s)"
                f"   homography {h['median']:7.3f} {h['p95']:7.3f} (fallbacks {h['fallbacks']})",
                flush=True,
            )
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    print("\n| scenario | seed | geometric median | geometric p95 | homography median "
          "| homography p95 |")  # fmt: skip
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        g, h = r["geometric"], r["homography"]
        print(f"| {r['scenario']} | {r['seed']} | {g['median']:.3f} | {g['p95']:.3f} | "
              f"{h['median']:.3f} | {h['p95']:.3f} |")  # fmt: skip
    worst_median = max(r["geometric"]["median"] for r in rows)
    worst_p95 = max(r["geometric"]["p95"] for r in rows)
    ok = worst_median <= 1.0 and worst_p95 <= 2.5
    print(f"\ngeometric worst median {worst_median:.3f} px (bar 1.0), worst p95 {worst_p95:.3f} "
          f"px (bar 2.5): {'PASS' if ok else 'FAIL'}")  # fmt: skip


# --- (b) paper scale ------------------------------------------------------------------------


class _World:
    """A procedural table scene: texture raster and a smooth height field, in world metres."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.res = 0.00025  # m per texture pixel
        self.x0, self.y0, size = 0.0, -0.45, 0.85
        n = int(size / self.res)
        tex = np.empty((n, n, 3), np.float32)
        tex[:] = (0.25, 0.22, 0.18)
        noise = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 6)
        tex *= (1.0 + 2.0 * noise)[..., None]
        for _ in range(700):
            c = rng.uniform(0, n, 2)
            half = rng.uniform(20, 160, 2)
            angle = rng.uniform(0, 180)
            box = cv2.boxPoints(((float(c[0]), float(c[1])), (float(2 * half[0]),
                                 float(2 * half[1])), float(angle)))  # fmt: skip
            colour = rng.dirichlet((1.0, 1.0, 1.0)) * rng.uniform(0.4, 1.6)
            cv2.fillConvexPoly(tex, box.astype(np.int32), colour.tolist(), lineType=cv2.LINE_AA)
        self.texture = np.clip(tex, 0.0, 1.0)
        self.mounds = [(rng.uniform(0.25, 0.55), rng.uniform(-0.25, 0.15), rng.uniform(0.03, 0.08),
                        rng.uniform(0.04, 0.06)) for _ in range(5)]  # fmt: skip

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.zeros_like(x)
        for mx, my, h, s in self.mounds:
            z += h * np.exp(-((x - mx) ** 2 + (y - my) ** 2) / (2 * s * s))
        return z

    def intersect(self, origins: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """Fixed-point ray / height-field intersection (the mounds are gentle)."""
        z = np.zeros(len(rays))
        for _ in range(12):
            t = (z - origins[:, 2]) / rays[:, 2]
            p = origins + t[:, None] * rays
            z = self.height(p[:, 0], p[:, 1])
        t = (z - origins[:, 2]) / rays[:, 2]
        return origins + t[:, None] * rays

    def colour(self, p: np.ndarray) -> np.ndarray:
        mx = ((p[:, 0] - self.x0) / self.res).astype(np.float32)
        my = ((p[:, 1] - self.y0) / self.res).astype(np.float32)
        n = len(mx)
        pad = -n % 1024  # remap takes maps of fewer than 32,767 rows and columns
        mx, my = np.pad(mx, (0, pad)).reshape(-1, 1024), np.pad(my, (0, pad)).reshape(-1, 1024)
        out = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR)
        return np.asarray(out.reshape(-1, 3)[:n], dtype=np.float32)


def _endmembers() -> np.ndarray:
    wl = np.asarray(CAMERA_WAVELENGTHS)
    red = 0.05 + 0.9 / (1 + np.exp(-(wl - 600) / 20))
    green = (
        0.05 + 0.8 * np.exp(-0.5 * ((wl - 540) / 40) ** 2) + 0.4 / (1 + np.exp(-(wl - 720) / 15))
    )
    blue = 0.05 + 0.8 * np.exp(-0.5 * ((wl - 460) / 40) ** 2)
    e = np.stack([red, green, blue]).astype(np.float32)
    return e / e.max(axis=1, keepdims=True)


def _envi(path: Path, lines: int) -> np.memmap:
    import spectral.io.envi as envi

    meta = {"lines": lines, "samples": SAMPLES, "bands": BANDS, "interleave": "bil",
            "data type": 12, "byte order": 0, "wavelength units": "Nanometers",
            "wavelength": [f"{w:.2f}" for w in CAMERA_WAVELENGTHS]}  # fmt: skip
    img = envi.create_image(str(path), meta, ext=".bil", force=True)
    return img.open_memmap(interleave="source", writable=True)


def make_paper_scan(out: Path, seed: int = 0) -> None:
    """Write a paper-scale scan folder (geometry exact, content procedural)."""
    rng = np.random.default_rng(seed)
    world = _World(seed)
    out.mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(exist_ok=True)
    ends = _endmembers()
    dark_level = (64 + 6 * rng.standard_normal((SAMPLES, BANDS))).astype(np.float32)
    scale = 3000.0
    # ToF frame.
    pose = look_down_pose(TOF_POS)
    u, v = np.meshgrid(np.arange(TOF_W, dtype=np.float64), np.arange(TOF_H, dtype=np.float64))
    rays = np.stack([(u - (TOF_W - 1) / 2) / TOF_F, (v - (TOF_H - 1) / 2) / TOF_F,
                     np.ones_like(u)], -1).reshape(-1, 3) @ pose[:3, :3].T  # fmt: skip
    pts = world.intersect(np.broadcast_to(pose[:3, 3], rays.shape), rays)
    lin = world.colour(pts)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    rgb = np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8).reshape(TOF_H, TOF_W, 3)
    cv2.imwrite(str(out / "tof_rgb.png"), rgb[..., ::-1])
    depth = ((pts - pose[:3, 3]) @ pose[:3, :3])[:, 2] + 0.001 * rng.standard_normal(len(pts))
    np.save(out / "tof_depth.npy", depth.astype(np.float32).reshape(TOF_H, TOF_W))
    del pts, rays, lin
    # References.
    dark = _envi(out / "dark.hdr", 100)
    white = _envi(out / "white.hdr", 100)
    for i in range(100):
        dark[i] = np.clip(np.rint(dark_level + 2.5 * rng.standard_normal(dark_level.shape)),
                          0, 4095).T  # fmt: skip
        w = dark_level + 0.99 * scale * np.ones((SAMPLES, 1), np.float32) * ends.max(axis=0)
        white[i] = np.clip(np.rint(w + 10 * rng.standard_normal(w.shape)), 0, 4095).T
    dark.flush()
    white.flush()
    del dark, white
    index: dict[str, Any] = {"classes": ["table"], "passes": []}
    pass_meta = []
    truths = []
    pixel_rays = np.stack([(np.arange(SAMPLES) - LINE_CX) / LINE_F, np.zeros(SAMPLES),
                           np.ones(SAMPLES)], -1)  # fmt: skip
    for k, x in enumerate((0.30, 0.40, 0.50)):
        speed = STEP / LINE_PERIOD
        nominal = {"x": x, "y_start": 0.19, "n_lines": LINES, "height": 0.70, "speed": speed,
                   "line_period": LINE_PERIOD, "yaw": 0.0}  # fmt: skip
        error = {
            "rail_offset": float(rng.normal(0, 0.003)),
            "speed_scale": 1.003,
            "yaw": float(np.deg2rad(0.25)),
            "cross_track": float(rng.uniform(-0.002, 0.002)),
        }
        y_nom = 0.19 - speed * LINE_PERIOD * np.arange(LINES)
        y_true = (
            0.19
            + error["rail_offset"]
            - speed * error["speed_scale"] * LINE_PERIOD * np.arange(LINES)
        )
        c, s = np.cos(error["yaw"]), np.sin(error["yaw"])
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ look_down_pose((0, 0, 0))[:3, :3]
        dirs = pixel_rays @ rot.T
        mm = _envi(out / f"pass_{k}.hdr", LINES)
        uv_all = np.empty((LINES, SAMPLES, 2), np.float32)
        for start in range(0, LINES, 50):
            n = min(50, LINES - start)
            origins = np.zeros((n, SAMPLES, 3))
            origins[:, :, 0] = x + error["cross_track"]
            origins[:, :, 1] = y_true[start : start + n, None]
            origins[:, :, 2] = 0.70
            d = np.broadcast_to(dirs, (n, SAMPLES, 3)).reshape(-1, 3)
            p = world.intersect(origins.reshape(-1, 3), d)
            weights = world.colour(p).reshape(n, SAMPLES, 3)
            refl = weights @ ends  # (n, S, B)
            counts = refl * scale
            counts += dark_level
            counts += 3.0 * rng.standard_normal(counts.shape, dtype=np.float32)
            np.clip(np.rint(counts), 0, 4095, out=counts)
            mm[start : start + n] = counts.astype(np.uint16).transpose(0, 2, 1)
            cam = (p - pose[:3, 3]) @ pose[:3, :3]
            u = TOF_F * cam[:, 0] / cam[:, 2] + (TOF_W - 1) / 2
            v = TOF_F * cam[:, 1] / cam[:, 2] + (TOF_H - 1) / 2
            uv_all[start : start + n] = np.stack([u, v], -1).reshape(n, SAMPLES, 2)
        mm.flush()
        del mm
        np.save(out / "truth" / f"pass_{k}_tof_uv.npy", uv_all)
        index["passes"].append(
            {"pass": k, "raw": f"pass_{k}.hdr", "tof_uv": f"pass_{k}_tof_uv.npy"}
        )
        poses = np.tile(look_down_pose((x, 0.0, 0.70)), (LINES, 1, 1))
        poses[:, 1, 3] = y_nom
        pass_meta.append(
            {**nominal, "rail_positions": y_nom.tolist(), "world_T_camera": poses.tolist()}
        )
        truths.append({"pass": k, "error": error})
    (out / "truth" / "index.json").write_text(json.dumps(index))
    (out / "truth" / "calibration.json").write_text(json.dumps({"passes": truths}))
    cameras = {
        "tof": {"intrinsics": {"fx": TOF_F, "fy": TOF_F, "cx": (TOF_W - 1) / 2,
                               "cy": (TOF_H - 1) / 2, "width": TOF_W, "height": TOF_H},
                "world_T_camera": pose.tolist()},
        "pushbroom": {"intrinsics": {"focal_length": LINE_F, "cx": LINE_CX, "width": SAMPLES,
                                     "bands": BANDS, "line_period": LINE_PERIOD},
                      "wavelength_nm": list(map(float, CAMERA_WAVELENGTHS)), "poses": "nominal",
                      "passes": pass_meta},
        "scenario": "paper-scale", "seed": seed,
    }  # fmt: skip
    (out / "cameras.json").write_text(json.dumps(cameras))


def register_child(scan: Path, save: Path | None) -> None:
    """The measured child: register, print the record as JSON (optionally save the scene)."""
    from clutterscope.perception import register_scan

    started = time.perf_counter()
    reg = register_scan(scan)
    total = time.perf_counter() - started
    record = dict(reg.record)
    record["total_seconds"] = round(total, 3)
    if save is not None:
        from clutterscope.detectors import save_scene

        t0 = time.perf_counter()
        save_scene(reg.scene, save, truth=reg.truth)
        record["save_seconds"] = round(time.perf_counter() - t0, 3)
    print(json.dumps(record))


def paper_scale(folder: Path, save: bool) -> None:
    if not (folder / "cameras.json").is_file():
        t0 = time.perf_counter()
        print(f"synthesising the paper-scale scan in {folder} ...", file=sys.stderr, flush=True)
        make_paper_scan(folder)
        print(f"  written in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    command = [sys.executable, __file__, "--child", str(folder)]
    if save:
        command += ["--child-save", str(folder / "registered")]
    seconds, peak, stdout = run_measured(command)
    record = json.loads(stdout.strip().splitlines()[-1])
    err = record.get("reprojection_error_px", {})
    print(f"\npaper scale: 3 x {LINES} lines x {SAMPLES} px x {BANDS} bands -> {TOF_W} x {TOF_H}")
    for stage, s in record["seconds"].items():
        print(f"  {stage:<20} {s:7.2f} s")
    print(f"  {'register_scan total':<20} {record['total_seconds']:7.2f} s  (bar 30 s)")
    if "save_seconds" in record:
        print(f"  {'save_scene':<20} {record['save_seconds']:7.2f} s")
    print(f"  child wall time {seconds:.1f} s, peak RSS {peak / 2**30:.2f} GiB (bar 8 GB)")
    print(f"  reprojection error: median {err.get('median')} px, p95 {err.get('p95')} px; "
          f"passes using features: {[p['used_features'] for p in record['passes']]}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=Path, default=Path("/tmp/clutterscope-bench-register"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--skip-table", action="store_true")
    parser.add_argument("--skip-paper", action="store_true")
    parser.add_argument("--save", action="store_true", help="also time save_scene at paper scale")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--child-save", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        warnings.simplefilter("ignore")
        register_child(args.child, args.child_save)
        return
    args.scans.mkdir(parents=True, exist_ok=True)
    if not args.skip_table:
        rows = bar_table(args.scans, args.seeds)
        print_table(rows)
    if not args.skip_paper:
        paper_scale(args.scans / "paper-scale", args.save)


if __name__ == "__main__":
    main()
