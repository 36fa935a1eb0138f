#!/usr/bin/env python3
"""Reference values and timings from geomloss itself for dexdeform's Sinkhorn score.

Runs `geomloss.SamplesLoss("sinkhorn", p=1, blur=1e-4)` (defaults: scaling 0.5, debias True),
forced to the "tensorized" backend (what "auto" picks up to 5000 x 5000 points; the "online"
backend needs KeOps), on point clouds made by the same recipe as `dexdeform bench emd`:
PCG32 (`dexdeform_core::rng::Pcg32`, re-implemented below bit for bit), one cloud per stream.

Writes tests/fixtures/geomloss_ref.json:
  - "cases": small clouds stored in full (coordinates as float32 values) with geomloss's value
    computed in float32 ("value", as DexDeform runs it) and in float64 ("value_f64");
  - "bench": the bench clouds (recipe + seed only) with geomloss's float32 value and wall time
    (2 torch threads), and the float64 value up to 2,000 points.

Usage (needs torch, geomloss, numpy; not part of CI):
  python bench/anchors/geomloss_ref.py [--out tests/fixtures/geomloss_ref.json] [--big 2000,10000]
"""
import argparse
import json
import platform
import time

import numpy as np
import torch
import geomloss

M64 = (1 << 64) - 1
MULT = 6364136223846793005


class Pcg32:
    """PCG-XSH-RR 64/32, identical to dexdeform_core::rng::Pcg32."""

    def __init__(self, seed, stream):
        self.state = 0
        self.inc = ((stream << 1) | 1) & M64
        self.next_u32()
        self.state = (self.state + seed) & M64
        self.next_u32()

    def next_u32(self):
        old = self.state
        self.state = (old * MULT + self.inc) & M64
        xorshifted = (((old >> 18) ^ old) >> 27) & 0xFFFFFFFF
        rot = old >> 59
        return ((xorshifted >> rot) | (xorshifted << ((-rot) & 31))) & 0xFFFFFFFF

    def uniform_f32(self):
        return np.float32(self.next_u32() >> 8) * np.float32(1.0 / 16777216.0)


# The bench recipe: uniform points in an axis-aligned box, x, y, z per point, f32 arithmetic
# `lo + (hi - lo) * u` exactly as Pcg32::range_f32. Must match native/src/cmd/bench/emd.rs.
BOX_A = ((0.35, 0.65), (0.05, 0.15), (0.45, 0.75))
BOX_B = ((0.40, 0.70), (0.05, 0.25), (0.40, 0.60))


def box_cloud(n, seed, stream, box):
    rng = Pcg32(seed, stream)
    out = np.empty((n, 3), dtype=np.float32)
    lo = [np.float32(b[0]) for b in box]
    hi = [np.float32(b[1]) for b in box]
    for i in range(n):
        for k in range(3):
            out[i, k] = lo[k] + (hi[k] - lo[k]) * rng.uniform_f32()
    return out


def sinkhorn(x, y, dtype=torch.float32):
    """geomloss's value for float32 clouds, computed in `dtype` (float32 as DexDeform runs it;
    float64 isolates the algorithm from float32 round-off)."""
    loss = geomloss.SamplesLoss("sinkhorn", p=1, blur=1e-4, backend="tensorized")
    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(dtype)
    yt = torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32)).to(dtype)
    t0 = time.perf_counter()
    v = loss(xt, yt).item()
    return v, time.perf_counter() - t0


def small_cases():
    rng = np.random.default_rng(20230501)
    cases = []

    def add(name, x, y):
        x = x.astype(np.float32)
        y = y.astype(np.float32)
        v, _ = sinkhorn(x, y)
        v64, _ = sinkhorn(x, y, torch.float64)
        cases.append({"name": name, "value": v, "value_f64": v64, "x": x.tolist(), "y": y.tolist()})

    a = rng.uniform([0.35, 0.05, 0.45], [0.65, 0.15, 0.75], size=(300, 3))
    add("box_vs_translated_box", a, a + np.array([0.03, 0.01, -0.02]))
    b = rng.uniform([0.40, 0.05, 0.40], [0.70, 0.25, 0.60], size=(250, 3))
    add("box_vs_other_box_300_250", a, b)
    # A disc (a flattened dough wrapper) against the same disc folded in half over x = 0.5.
    r = 0.16 * np.sqrt(rng.uniform(size=400))
    th = rng.uniform(0, 2 * np.pi, size=400)
    disc = np.stack([0.5 + r * np.cos(th), 0.06 + rng.uniform(-0.01, 0.01, 400), 0.6 + r * np.sin(th)], 1)
    folded = disc.copy()
    m = folded[:, 0] > 0.5
    folded[m, 0] = 1.0 - folded[m, 0]
    folded[m, 1] = 0.12 - folded[m, 1] + 0.02
    add("disc_vs_folded_disc", disc, folded)
    g = rng.normal([0.5, 0.2, 0.5], 0.05, size=(200, 3))
    add("gaussian_vs_box_200_300", g, a)
    return cases


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tests/fixtures/geomloss_ref.json")
    ap.add_argument("--big", default="2000,10000")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(2)
    cases = small_cases()
    bench = []
    for n in [int(s) for s in args.big.split(",") if s]:
        x = box_cloud(n, args.seed, 1, BOX_A)
        y = box_cloud(n, args.seed, 2, BOX_B)
        v, dt = sinkhorn(x, y)
        print(f"n={n}: geomloss {v:.9g} in {dt:.3f} s", flush=True)
        entry = {"points": n, "seed": args.seed, "value": v, "seconds": dt, "threads": 2}
        if n <= 2000:
            entry["value_f64"], _ = sinkhorn(x, y, torch.float64)
        bench.append(entry)
    doc = {
        "generator": "bench/anchors/geomloss_ref.py",
        "loss": 'geomloss.SamplesLoss("sinkhorn", p=1, blur=1e-4, backend="tensorized")',
        "geomloss": geomloss.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "bench_recipe": {"box_a": BOX_A, "box_b": BOX_B, "stream_a": 1, "stream_b": 2},
        "cases": cases,
        "bench": bench,
    }
    with open(args.out + ".tmp", "w") as f:
        json.dump(doc, f)
    import os

    os.replace(args.out + ".tmp", args.out)
    print(f"wrote {args.out}: {len(cases)} cases, {len(bench)} bench clouds")


if __name__ == "__main__":
    main()
