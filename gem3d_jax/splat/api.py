"""The public entry point: ``render(gaussians, rig, height, width, background)``, and the choice of the raster
backend (``resolve_backend``: the Pallas GPU kernel where a probe render shows it works, else the tiled XLA path)."""

from __future__ import annotations

import math
import threading
import warnings
from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gem3d_jax.geometry.camera import Rig, validate_resolution
from gem3d_jax.splat import binning, pallas_gpu, raster, tiled
from gem3d_jax.splat.dense import render_dense
from gem3d_jax.splat.projection import Projected, project
from gem3d_jax.splat.types import Gaussians, RasterConfig, SplatOutput, check_bwd_groups

BACKENDS = ("auto", "tiled", "pallas", "dense")
TILE_SIZES = (4, 8, 16, 32)


def _validate(gaussians: Gaussians, rig: Rig, height, width, background, backend, tile_size, tile_capacity,
              max_intersections, chunk):
    validate_resolution(height, width)
    if backend not in BACKENDS:
        raise ValueError(f"unknown splat backend {backend!r}; choose one of {list(BACKENDS)}")
    if tile_size not in TILE_SIZES:
        raise ValueError(f"tile_size must be one of {TILE_SIZES}, got {tile_size!r}")
    if not isinstance(tile_capacity, (int, np.integer)) or tile_capacity < 1:
        raise ValueError(f"tile_capacity must be a positive int, got {tile_capacity!r}")
    if max_intersections is not None and (not isinstance(max_intersections, (int, np.integer))
                                          or max_intersections < 1):
        raise ValueError(f"max_intersections must be a positive int or None, got {max_intersections!r}")
    if not isinstance(chunk, (int, np.integer)) or chunk < 1 or chunk > binning.PAD or chunk & (chunk - 1):
        raise ValueError(f"chunk must be a power of two in [1, {binning.PAD}], got {chunk!r}")
    m = gaussians.means
    if m.ndim < 2 or m.shape[-1] != 3:
        raise ValueError(f"gaussians.means must have shape (..., N, 3), got {m.shape}")
    batch, n = m.shape[:-2], m.shape[-2]
    want = {"quats": batch + (n, 4), "scales": batch + (n, 3), "opacities": batch + (n,)}
    for name, shape in want.items():
        got = getattr(gaussians, name).shape
        if tuple(got) != shape:
            raise ValueError(f"gaussians.{name} must have shape {shape} to match means {m.shape}, got {got}")
    c = gaussians.colors.shape
    if not (tuple(c) == batch + (n, 3) or (len(c) == len(batch) + 3 and tuple(c[:-2]) == batch + (n,)
                                            and c[-2] in (1, 4) and c[-1] == 3)):
        raise ValueError(f"gaussians.colors must have shape {batch + (n, 3)} (RGB) or {batch + (n, 1, 3)} / "
                         f"{batch + (n, 4, 3)} (SH degree 0 / 1), got {tuple(c)}")
    if rig.K.ndim < 3 or rig.K.shape[-2:] != (3, 3) or rig.cam2world.shape[-2:] != (4, 4):
        raise ValueError(f"rig must have K (..., V, 3, 3) and cam2world (..., V, 4, 4), got {rig.K.shape}, "
                         f"{rig.cam2world.shape}")
    if rig.K.shape[:-2] != rig.cam2world.shape[:-2]:
        raise ValueError(f"rig.K {rig.K.shape} and rig.cam2world {rig.cam2world.shape} disagree in views/batch")
    rb = rig.K.shape[:-3]
    if rb and rb != batch:
        raise ValueError(f"rig batch shape {rb} must be () or match the Gaussians' batch shape {batch}")
    bg = np.shape(background)
    if bg not in ((), (3,)) and bg != batch + (3,):
        raise ValueError(f"background must be a scalar or have shape (3,) (or {batch + (3,)}), got {bg}")
    if backend != "dense":  # the uint32 sort key must hold (scene, view, tile) and the depth rank
        tiles = math.ceil(height / tile_size) * math.ceil(width / tile_size)
        binning.key_bits(math.prod(batch) * rig.K.shape[-3], tiles, n)


def resolve_backend(backend: str = "auto", *, interpret: bool = False, chunk: int = 4, num_warps: int = 8,
                    tile_size: int = 16, warn: bool = True) -> str:
    """The path ``render`` will actually take: 'tiled' (XLA), 'pallas' (GPU kernel) or 'dense'.

    'auto' is 'pallas' on a GPU where the kernel compiles and matches the XLA path on a probe problem, else
    'tiled'. 'pallas' falls back to 'tiled' with a RuntimeWarning when the kernel is unavailable; with
    ``interpret=True`` it runs the kernel in Pallas interpret mode (any platform, slow; for tests).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown splat backend {backend!r}; choose one of {list(BACKENDS)}")
    if backend in ("tiled", "dense"):
        return backend
    if interpret:
        if backend == "pallas":
            err = pallas_gpu.import_error()
            if err is None:
                return "pallas"
            if warn:
                _warn_fallback(err)
        return "tiled"
    if jax.default_backend() != "gpu":
        if backend == "pallas" and warn:
            _warn_fallback(f"no GPU (platform {jax.default_backend()!r}); pass interpret=True to emulate")
        return "tiled"
    err = probe_pallas(chunk=chunk, num_warps=num_warps, tile_size=tile_size)
    if err is None:
        return "pallas"
    if warn:
        _warn_fallback(err)
    return "tiled"


def _warn_fallback(reason: str) -> None:
    warnings.warn(
        f"gem3d_jax.splat: the Pallas GPU kernel is unavailable ({reason}); using the tiled XLA path instead",
        RuntimeWarning,
        stacklevel=3,
    )


def render(
    gaussians: Gaussians,
    rig: Rig,
    height: int,
    width: int,
    background: float | Sequence[float] | jax.Array = (0.0, 0.0, 0.0),
    *,
    backend: str = "auto",
    tile_capacity: int = 1024,
    max_intersections: int | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
    tile_size: int = 16,
    chunk: int | None = None,
    num_warps: int = 8,
    interpret: bool = False,
    bwd_groups: int = 1,
) -> SplatOutput:
    """Renders 3D Gaussians into the cameras of a rig (3DGS / gsplat 'classic' maths, SH degree 0 or 1).

    gaussians: ``Gaussians`` with means (N, 3) world metres, quats (N, 4) (w, x, y, z), scales (N, 3) metres,
        opacities (N,), colors (N, 3) RGB or (N, K, 3) SH (K = 1, 4). Leading batch axes (B, ...) on every
        field render B scenes; this gives the same result as ``jax.vmap(render)`` and is faster on GPU (the
        whole batch is binned with one flat sort and rasterised in one kernel launch).
    rig: ``gem3d_jax.geometry.Rig`` with K (V, 3, 3) and cam2world (V, 4, 4) (OpenCV axes, pixel centres at
        (j + 0.5, i + 0.5)); or (B, V, ...) for one rig per scene.
    height, width: image size in pixels (static). background: scalar or (3,) RGB added as T_final * bg.
    backend: 'auto' (Pallas GPU kernel where it works, else tiled XLA), 'tiled', 'pallas' or 'dense' (the
        O(V H W N) test reference). ``resolve_backend`` tells which one runs.
    tile_capacity: static length of each tile's list. A longer list keeps its ``tile_capacity`` nearest
        Gaussians and drops the farthest ones (counted in ``overflow``); this only changes the image where
        the kept ones leave T > 1e-4.
    max_intersections: static size of the intersection buffer per scene (default: all tiles x capacity,
        which can only overflow together with a tile). When the buffer of a batch is full, the (view, Gaussian)
        pairs of highest depth rank are dropped (counted in ``overflow``); a tighter value makes the sort cheaper.
    near_plane, far_plane: metres; centres with camera z outside are culled. eps2d: low-pass added to the 2D
        covariance (px^2). radius_clip: Gaussians with both pixel radii <= this are culled.
    tile_size: 16 as in gsplat (4, 8, 32 allowed). chunk: list entries per compositing step (power of two;
        default 4 for the kernel, whose (chunk x 256) arrays live in registers, 32 for the XLA path on CPU and
        64 on GPU, where each step of its while loop costs kernel launches).
    num_warps: Triton warps per tile program (8: one pixel per thread for 16x16 tiles).
    interpret: run the Pallas kernel in interpret mode.
    bwd_groups: the Pallas backward's partial sums per tile (1; ``num_warps`` = one per warp): an experiment of
        the kernel-v2 work (``RasterConfig.bwd_groups``), not yet measured to be faster.

    Returns ``SplatOutput``: rgb (V, H, W, 3), alpha (V, H, W), depth (V, H, W) = sum_i w_i z_i (camera z of
    the centres, alpha-composited, no background), overflow (V,) int32 dropped intersections,
    max_tile_count (V,) int32 longest tile list, num_intersections (V,) int32 (batch axes in front for batched
    input).
    Differentiable (``jax.grad``) w.r.t. every Gaussian field and the background; jit- and vmap-safe.
    """
    _validate(gaussians, rig, height, width, background, backend, tile_size, tile_capacity, max_intersections,
              4 if chunk is None else chunk)
    check_bwd_groups(int(bwd_groups) if isinstance(bwd_groups, np.integer) else bwd_groups, tile_size)
    resolved = resolve_backend(backend, interpret=interpret, chunk=4 if chunk is None else chunk,
                               num_warps=num_warps, tile_size=tile_size)
    if chunk is None:
        chunk = 4 if resolved == "pallas" else (64 if jax.default_backend() == "gpu" else 32)
    return render_resolved(
        gaussians, rig, height, width, background, backend=resolved, tile_capacity=int(tile_capacity),
        max_intersections=None if max_intersections is None else int(max_intersections), near_plane=near_plane,
        far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip, tile_size=tile_size, chunk=int(chunk),
        num_warps=num_warps, interpret=interpret, bwd_groups=int(bwd_groups),
    )


def count_intersections(gaussians: Gaussians, rig: Rig, height: int, width: int, *, tile_size: int = 16,
                        near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
                        radius_clip: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Sizes ``render``'s static buffers for one scene: returns (intersections per view (V,) int32, longest
    tile list per view (V,) int32), i.e. what ``max_intersections`` (their sum) and ``tile_capacity`` must hold
    for an exact render. Cheap: projection and a tile histogram, no sort."""
    return _count(gaussians, rig.K, rig.cam2world, height=height, width=width, tile_size=tile_size,
                  near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip)


@partial(jax.jit, static_argnames=("height", "width", "tile_size", "near_plane", "far_plane", "eps2d", "radius_clip"))
def _count(gaussians, K, cam2world, *, height, width, tile_size, near_plane, far_plane, eps2d, radius_clip):
    proj = project(gaussians, K, cam2world, height, width, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
                   radius_clip=radius_clip)
    hist = binning.tile_histogram(proj, height, width, tile_size)
    return hist.sum((1, 2)).astype(jnp.int32), hist.max((1, 2)).astype(jnp.int32)


def render_resolved(gaussians, rig, height, width, background, *, backend, **static) -> SplatOutput:
    """``render`` without validation or backend resolution (``backend`` in 'tiled', 'pallas', 'dense').

    Leading batch axes are flattened into one scene axis B and folded into the view axis (B * V "views"), so
    a batch of scenes is binned with one flat uint32 sort and rasterised by one kernel launch.
    """
    batch = gaussians.means.shape[:-2]
    nb = math.prod(batch)
    flat = lambda x, k: x.reshape((nb,) + x.shape[k:])  # noqa: E731
    g = jax.tree_util.tree_map(lambda x: flat(x, len(batch)), gaussians)
    nrb = rig.K.ndim - 3
    K = flat(rig.K, nrb) if nrb else jnp.broadcast_to(rig.K, (nb,) + rig.K.shape)
    c2w = flat(rig.cam2world, nrb) if nrb else jnp.broadcast_to(rig.cam2world, (nb,) + rig.cam2world.shape)
    bg = jnp.asarray(background, jnp.float32)
    bg = flat(bg, bg.ndim - 1) if bg.ndim > 1 else jnp.broadcast_to(bg, (nb, 3))
    out = _render_batch(g, K, c2w, bg, height=height, width=width, backend=backend, **static)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)


@partial(jax.jit, static_argnames=("height", "width", "backend", "tile_capacity", "max_intersections", "near_plane",
                                   "far_plane", "eps2d", "radius_clip", "tile_size", "chunk", "num_warps",
                                   "interpret", "bwd_groups"))
def _render_batch(gaussians, K, cam2world, bg, *, height, width, backend, tile_capacity, max_intersections,
                  near_plane, far_plane, eps2d, radius_clip, tile_size, chunk, num_warps, interpret,
                  bwd_groups=1) -> SplatOutput:
    """B scenes: gaussians fields (B, N, ...), K (B, V, 3, 3), cam2world (B, V, 4, 4), bg (B, 3)."""
    popts = dict(near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip)
    if backend == "dense":
        dense = lambda g, k, c, b: render_dense(g, k, c, height, width, b, **popts)  # noqa: E731
        return jax.vmap(dense)(gaussians, K, cam2world, bg)
    B, V = K.shape[:2]
    tiles_x = math.ceil(width / tile_size)
    tiles_y = math.ceil(height / tile_size)
    G = B * V * tiles_x * tiles_y
    cap_total = B * max_intersections if max_intersections is not None else G * tile_capacity
    proj = jax.vmap(lambda g, k, c: project(g, k, c, height, width, **popts))(gaussians, K, cam2world)
    # Fold scenes into views: (B, F, V, N) -> (F, B * V, N).
    N = proj.feats.shape[-1]
    proj = Projected(
        feats=jnp.moveaxis(proj.feats, 0, 1).reshape(-1, B * V, N).astype(jnp.float32),
        radius=jnp.moveaxis(proj.radius, 0, 1).reshape(2, B * V, N),
        valid=proj.valid.reshape(B * V, N),
    )
    bins = binning.bin_gaussians(proj, height, width, tile_size=tile_size, tile_capacity=tile_capacity,
                                 max_intersections=cap_total)
    cfg = RasterConfig(tiles_x=tiles_x, tiles_y=tiles_y, tile_size=tile_size, capacity=tile_capacity, chunk=chunk,
                       backend="pallas" if backend == "pallas" else "xla", interpret=interpret, num_warps=num_warps,
                       bwd_groups=bwd_groups)
    C, D, T = raster.raster(cfg, bins.feats, bins.start, bins.count, bins.tile_of)
    C = tiled.tiles_to_images(jnp.moveaxis(C, 0, -1), B * V, cfg, height, width)
    D = tiled.tiles_to_images(D, B * V, cfg, height, width)
    T = tiled.tiles_to_images(T, B * V, cfg, height, width)
    split = lambda x: x.reshape((B, V) + x.shape[1:])  # noqa: E731
    C, D, T = split(C), split(D), split(T)
    rgb = C + T[..., None] * bg[:, None, None, None, :]
    return SplatOutput(rgb=rgb, alpha=1.0 - T, depth=D, overflow=split(bins.overflow),
                       max_tile_count=split(bins.max_count), num_intersections=split(bins.wanted))


# ---------------------------------------------------------------------------------------------------------------
# Availability of the Pallas kernel: compile and run it once on a tiny problem and compare with the XLA path.

_PROBE_CACHE: dict[tuple, str | None] = {}


def _probe_problem():
    """A tiny, fixed, dense two-tile problem (one 32x16 view), built in numpy."""
    rng = np.random.default_rng(0)
    n = 96
    means = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.15, 0.15, n), rng.uniform(-0.2, 0.2, n)], -1)
    q = rng.normal(size=(n, 4))
    g = Gaussians(
        means=jnp.asarray(means, jnp.float32),
        quats=jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), jnp.float32),
        scales=jnp.asarray(rng.uniform(0.01, 0.05, (n, 3)), jnp.float32),
        opacities=jnp.asarray(rng.uniform(0.2, 0.9, n), jnp.float32),
        colors=jnp.asarray(rng.uniform(0, 1, (n, 3)), jnp.float32),
    )
    K = np.array([[[40.0, 0, 16.0], [0, 40.0, 8.0], [0, 0, 1]]], np.float32)
    c2w = np.eye(4, dtype=np.float32)[None].copy()
    c2w[0, 2, 3] = -1.0  # camera at z = -1 looking along +z at the origin
    return g, jnp.asarray(K), jnp.asarray(c2w)


def probe_pallas(chunk: int = 4, num_warps: int = 8, tile_size: int = 16, interpret: bool = False) -> str | None:
    """Compiles and runs the kernels (forward and backward) on a tiny problem and compares them with the XLA
    path. Returns None if they work, else the reason (a string). Cached per configuration and platform."""
    key = (chunk, num_warps, tile_size, interpret, jax.default_backend())
    if key in _PROBE_CACHE:
        return _PROBE_CACHE[key]
    err = pallas_gpu.import_error()
    if err is None:
        # In a fresh thread: JAX's trace state is per thread, so the probe compiles and runs eagerly even when
        # ``render`` is being traced under the caller's jit / vmap / grad.
        box: list = []

        def work():
            try:
                box.append(_run_probe(chunk, num_warps, tile_size, interpret))
            except Exception as e:  # lowering / compile / runtime failure of the kernel
                msg = str(e).strip().splitlines()
                box.append(f"{type(e).__name__}: {msg[0][:300] if msg else ''}")

        t = threading.Thread(target=work, name="splat-pallas-probe")
        t.start()
        t.join()
        err = box[0] if box else "probe thread died"
    _PROBE_CACHE[key] = err
    return err


def _run_probe(chunk, num_warps, tile_size, interpret) -> str | None:
    g, K, c2w = _probe_problem()
    rig = Rig(K=K, cam2world=c2w)
    opts = dict(tile_capacity=128, max_intersections=None, near_plane=0.01, far_plane=1e10, eps2d=0.3,
                radius_clip=0.0, tile_size=tile_size, chunk=chunk, num_warps=num_warps, interpret=interpret)

    def loss(gs, backend):
        out = render_resolved(gs, rig, 16, 32, (0.1, 0.2, 0.3), backend=backend, **opts)
        w = jnp.linspace(0.5, 1.5, out.rgb.size).reshape(out.rgb.shape)
        return jnp.sum(out.rgb * w) + jnp.sum(out.depth) + jnp.sum(out.alpha), out

    (_, ok), gk = jax.jit(jax.value_and_grad(lambda x: loss(x, "pallas"), has_aux=True))(g)
    (_, ox), gx = jax.jit(jax.value_and_grad(lambda x: loss(x, "tiled"), has_aux=True))(g)
    img_err = float(np.max(np.abs(np.asarray(ok.rgb) - np.asarray(ox.rgb))))
    cover = float(np.mean(np.asarray(ox.alpha) > 0.5))
    gerr = max(
        float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / (np.linalg.norm(np.asarray(b)) + 1e-12))
        for a, b in zip(jax.tree_util.tree_leaves(gk), jax.tree_util.tree_leaves(gx))
    )
    if not (np.isfinite(img_err) and img_err < 1e-3):
        return f"kernel forward disagrees with the XLA path (max |diff| = {img_err:.3g})"
    if not (np.isfinite(gerr) and gerr < 1e-2):
        return f"kernel backward disagrees with the XLA path (relative gradient error {gerr:.3g})"
    if cover < 0.2:  # the probe scene must exercise compositing
        return f"probe scene too sparse (coverage {cover:.2f})"
    return None
