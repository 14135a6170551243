"""Is turn_tap's grasp yaw readable from the voxel grid the policy sees? (issue 12's diagnostic; results/policy_small.md)

No learning: per demonstration, the front camera's points at the episode's first frame (the observation the policy
predicts its first keyframes from) near the grasp (within --radius in xy of the expert's grasp position, within
--dz of its height: the handle's lever bar), and the bar's axis estimated by principal components from
  'points'      the back-projected points themselves (what the pixels hold),
  'centroids D' the mean position of the points in each occupied voxel of a D^3 grid over the preset's bounds
                (the policy's input carries it: the voxel's mean xyz channels),
  'centres D'   the occupied voxels' centres (occupancy alone).
The estimate is compared with the expert's grasp yaw modulo 180 deg after removing one constant offset (the gripper
closes across the bar: its yaw is the bar's axis + 90 deg); the error is folded into (-90, 90]. A policy needs
|error| <= ~15 deg on turn_tap (results/tolerance.md) and its rotation bins are 5 deg wide.

    python -m benchmarks.yaw_readability DATA_ROOT [--task turn_tap] [--D 32,48,64,100] [--preset small]
    python -m benchmarks.yaw_readability runs/data_small/front --D 32,48,64,100
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def axis_angle(xy: np.ndarray) -> float:
    """Angle (rad, mod pi) of the first principal axis of (N, 2) points (N >= 2); nan when fewer."""
    if len(xy) < 2:
        return float("nan")
    c = xy - xy.mean(0)
    w, v = np.linalg.eigh(c.T @ c)
    a = v[:, -1]
    return float(np.arctan2(a[1], a[0]) % np.pi)


def fold(a: np.ndarray) -> np.ndarray:
    """Angles (rad) folded into (-pi/2, pi/2] (mod pi): the grasp's ``envs.tasks.grasp.fold_yaw``."""
    from envs.tasks.grasp import fold_yaw

    return np.asarray(fold_yaw(np.asarray(a, np.float64)))


def voxel_points(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, D: int) -> tuple[np.ndarray, np.ndarray]:
    """(centroids (M, 3), centres (M, 3)) of the occupied voxels of a D^3 grid over [lo, hi] (the policy's voxel
    indices: ``geometry.voxel_coords``)."""
    from gem3d_jax import geometry as geo

    size = (hi - lo) / D
    ijk = np.asarray(geo.voxel_coords(np.asarray(pts, np.float32), np.stack([lo, hi]), D)[0])
    keys, inv = np.unique(ijk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cen = np.zeros((len(keys), 3))
    np.add.at(cen, inv, pts)
    cen /= np.bincount(inv, minlength=len(keys))[:, None]
    return cen, lo + (keys + 0.5) * size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("data_root", help="a folder of front-view demonstrations (experiments.collect --views front)")
    ap.add_argument("--task", default="turn_tap")
    ap.add_argument("--D", default="32,48,64,100", help="grid sizes (voxels per axis over the preset's bounds)")
    ap.add_argument("--preset", default="small", help="the policy preset whose bounds the grids span")
    ap.add_argument("--radius", type=float, default=0.05, help="metres in xy around the grasp position")
    ap.add_argument("--dz", type=float, default=0.012, help="metres in z around the grasp height")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    a = ap.parse_args(argv)
    try:
        Ds = [int(d) for d in a.D.split(",") if d]
    except ValueError:
        ap.error(f"--D must be comma-separated ints, got {a.D!r}")
    if not Ds or min(Ds) < 2:
        ap.error(f"--D must be ints >= 2, got {a.D!r}")

    from envs import episodes as ep_lib
    from experiments import configs
    from gem3d_jax import geometry as geo

    bounds = np.asarray(configs.policy_preset(a.preset).policy.bounds, np.float64)
    lo, hi = bounds[:3], bounds[3:]
    paths = ep_lib.list_episodes(a.data_root, a.task)
    if not paths:
        raise SystemExit(f"no {a.task} episodes under {a.data_root!r}")
    est = {"points": []} | {f"centroids {D}": [] for D in Ds} | {f"centres {D}": [] for D in Ds}
    labels, npts, res = [], [], None
    for p in paths:
        z = np.load(p, allow_pickle=False)
        res = z["rgb"].shape[2:4]
        # the first stored frame of the front camera, back-projected as the policy's observation is
        pw, valid = geo.backproject(ep_lib.decode_depth(z["depth"][0, 0]), z["K"][0], z["cam2world"][0])
        world = np.asarray(pw, np.float64)[np.asarray(valid)]
        g = z["expert_pos"][1].astype(np.float64)  # the grasp keyframe: the TCP on the handle's hinge axis
        yaw = float(geo.quat_yaw(z["expert_quat"][1]))
        near = (np.hypot(world[:, 0] - g[0], world[:, 1] - g[1]) < a.radius) & (np.abs(world[:, 2] - g[2]) < a.dz)
        pts = world[near]
        labels.append(yaw)
        npts.append(len(pts))
        est["points"].append(axis_angle(pts[:, :2]))
        for D in Ds:
            cen, ctr = voxel_points(pts, lo, hi, D) if len(pts) else (np.zeros((0, 3)), np.zeros((0, 3)))
            est[f"centroids {D}"].append(axis_angle(cen[:, :2]))
            est[f"centres {D}"].append(axis_angle(ctr[:, :2]))
    labels = np.asarray(labels)
    lines = [f"# Is the {a.task} grasp yaw readable from the grid? ({len(paths)} demonstrations, views "
             f"{res[0]}x{res[1]}, {a.preset} bounds)", "",
             f"`python -m benchmarks.yaw_readability {' '.join(argv if argv is not None else sys.argv[1:])}`; points "
             f"near the grasp: median {int(np.median(npts))} (min {min(npts)}); bar-axis estimate minus the grasp "
             "yaw, mod 180 deg, after one constant offset (the circular mean); voxel size in cm.", "",
             "| estimate from | voxel cm | median abs error (deg) | within 7.5 deg | within 15 deg | undefined |",
             "|---|---|---|---|---|---|"]
    for name, vals in est.items():
        e = np.asarray(vals)
        ok = np.isfinite(e)
        diff = fold(e[ok] - labels[ok])
        off = np.angle(np.mean(np.exp(2j * diff))) / 2  # the constant offset, mod pi
        err = np.degrees(np.abs(fold(diff - off)))
        vox = "-" if name == "points" else f"{100 * (hi[0] - lo[0]) / int(name.split()[1]):.2f}"
        med = f"{np.median(err):.1f}" if len(err) else "-"
        lines.append(f"| {name} | {vox} | {med} | {np.mean(err <= 7.5) * 100:.0f}% | {np.mean(err <= 15) * 100:.0f}% "
                     f"| {int((~ok).sum())} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
