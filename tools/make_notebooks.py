"""Writes notebooks/*.ipynb from the cell sources below: edit here, then run ``python tools/make_notebooks.py``
(outputs empty), or ``python tools/make_notebooks.py --execute DIR`` to execute each notebook on the tiny artefacts
in DIR (the test suite's session fixture layout: DIR/data, DIR/pretrain, DIR/policy) and store it with its outputs,
machine paths replaced, so that the notebooks read on a code host. CI executes them again either way."""

import os
import sys

import nbformat as nbf

PATHS = []

INSTALL = '''# Colab: install the project (skipped when run from a checkout, e.g. by the test suite)
import os, sys
REPO_URL = ""  # on Colab: this repository's clone URL (git https URL), or set GEM3D_REPO_URL
if "google.colab" in sys.modules and not os.path.exists("gem3d-jax"):
    REPO_URL = REPO_URL or os.environ.get("GEM3D_REPO_URL", "")
    if not REPO_URL:
        raise SystemExit("set REPO_URL in this cell to the clone URL of gem3d-jax, then run it again")
    !git clone $REPO_URL gem3d-jax && pip install -q -e gem3d-jax
    os.chdir("gem3d-jax")
os.environ.setdefault("MUJOCO_GL", "egl")
# Run from notebooks/ or the repository root: make the project importable either way.
root = os.path.abspath("..") if os.path.basename(os.getcwd()) == "notebooks" else os.getcwd()
sys.path.insert(0, root)
os.chdir(root)'''


def nb(cells, path):
    n = nbf.v4.new_notebook()
    n["metadata"] = {"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
                     "language_info": {"name": "python"}}
    out = []
    for kind, src in cells:
        out.append(nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src))
    n["cells"] = out
    nbf.write(n, path)
    PATHS.append(path)


def execute(path: str, artefacts: str) -> None:
    """Run ``path`` top to bottom on ``artefacts`` and store it with its outputs (machine paths replaced)."""
    import time

    from nbclient import NotebookClient

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    n = nbf.read(path, as_version=4)
    os.environ["GEM3D_TINY_ARTIFACTS"] = os.path.abspath(artefacts)
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"  # figures become outputs
    t = time.perf_counter()
    NotebookClient(n, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": os.path.join(root, "notebooks")}}).execute()
    subs = ((os.path.abspath(artefacts), "<tiny artefacts>"), (root, "<repo>"), (os.path.expanduser("~"), "~"))
    for c in n.cells:
        c.get("metadata", {}).pop("execution", None)
        if c.cell_type == "code":  # library warnings on stderr name this machine's paths and help no reader
            c["outputs"] = [o for o in c["outputs"] if not (o.get("output_type") == "stream" and o.get("name") == "stderr")]
        for o in c.get("outputs", []):
            if o.get("output_type") == "error":
                raise RuntimeError(f"{path}: a cell failed: {o.get('ename')}: {o.get('evalue')}")
            if "text" in o:
                for a, b in subs:
                    o["text"] = o["text"].replace(a, b)
            for k, v in o.get("data", {}).items():
                if k.startswith("text/") and isinstance(v, str):
                    for a, b in subs:
                        v = v.replace(a, b)
                    o["data"][k] = v
    nbf.write(n, path)
    print(f"{path}: executed with outputs in {time.perf_counter() - t:.0f} s")


nb([
    ("md", "# 01 · The batched MJX tabletop world\n\nBuild a task scene, render it from the 8 surrounding "
           "pretraining cameras and the policy's front camera with the pure-JAX ray caster, look at depth and "
           "segmentation, and back-project the views into a fused point cloud. No physics is compiled here "
           "(the reset is kinematics only), so this runs in seconds on a CPU."),
    ("code", INSTALL),
    ("code", '''import jax, jax.numpy as jnp, numpy as np
import matplotlib.pyplot as plt
import envs
from envs import cameras
from gem3d_jax import geometry as geo

print("tasks:", envs.ALL_TASKS)
env = envs.load("close_jar")
state = jax.jit(env.reset)(jax.random.key(0), 3)
print(env.instruction(3), "| geoms:", env.mj_model.ngeom, "| renderer:", env.renderer)'''),
    ("md", "## Cameras as data\nA rig is `K (V,3,3)` + `cam2world (V,4,4)` (OpenCV convention). `surround8` is the "
           "8 pretraining cameras plus the front camera (last)."),
    ("code", '''H = W = 64
rig = cameras.named_rig("surround8", H, W)
obs = jax.jit(lambda s, r: env.render(s, r, H, W))(state, rig)
fig, ax = plt.subplots(3, 9, figsize=(16, 5.5))
for v in range(9):
    ax[0, v].imshow(np.asarray(obs.rgb[v])); ax[0, v].set_title("front" if v == 8 else f"surround {v}", fontsize=8)
    ax[1, v].imshow(np.asarray(obs.depth[v]), cmap="viridis")
    ax[2, v].imshow(np.asarray(obs.seg[v]), cmap="tab20")
for a in ax.ravel(): a.axis("off")
ax[0, 0].set_ylabel("rgb"); plt.tight_layout(); plt.show()'''),
    ("md", "## Another scene\nThe twelve tasks live in nine scenes (`envs.TASK_SCENES`); here the drawer scene of "
           "`open_drawer`, one reset per variation, from the front camera."),
    ("code", '''drawer = envs.load("open_drawer")
front = cameras.named_rig("front", H, W)
reset_d = jax.jit(drawer.reset)
fig, ax = plt.subplots(1, drawer.num_variations, figsize=(9, 3))
for v in range(drawer.num_variations):
    s = reset_d(jax.random.key(v), v)
    ax[v].imshow(np.asarray(drawer.render(s, front, H, W).rgb[0])); ax[v].set_title(drawer.instruction(v), fontsize=8)
    ax[v].axis("off")
plt.show()'''),
    ("md", "## View shifts\nThe front camera rotated about the robot base: moderate (|a| <= 30 deg) and large "
           "(60-90 deg), as in the paper's evaluation."),
    ("code", '''az = [0.0, 20.0, -30.0, 75.0, -90.0]
rigs = cameras.shifted_front_rigs(az, H, W)
imgs = [env.render(state, cameras.Rig(K=rigs.K[i], cam2world=rigs.cam2world[i]), H, W).rgb[0] for i in range(len(az))]
fig, ax = plt.subplots(1, len(az), figsize=(12, 2.6))
for a, im, t in zip(ax, imgs, az): a.imshow(np.asarray(im)); a.set_title(f"azimuth {t:+.0f}"); a.axis("off")
plt.show()'''),
    ("md", "## Back-projection\nEvery view's metric depth back-projects to world points; fused and cropped to the "
           "scene bounds they form the ground-truth cloud the pretraining Chamfer loss uses."),
    ("code", '''pts, valid = jax.vmap(geo.backproject)(obs.depth, rig.K, rig.cam2world)
bounds = jnp.asarray(envs.workspace.bounds_array())
keep = valid & geo.in_bounds(pts, bounds)
P = np.asarray(pts[keep]); C = np.asarray(obs.rgb[keep])
print(f"{len(P)} fused points inside the bounds")
sel = np.random.default_rng(0).choice(len(P), min(4000, len(P)), replace=False)
fig = plt.figure(figsize=(6, 5)); ax3 = fig.add_subplot(projection="3d")
ax3.scatter(P[sel, 0], P[sel, 1], P[sel, 2], c=C[sel], s=2)
ax3.set_xlabel("x"); ax3.set_ylabel("y"); ax3.set_zlabel("z"); plt.show()
assert len(P) > 1000'''),
], "notebooks/01_envs.ipynb")

nb([
    ("md", "# 02 · GEM3D pretraining (tiny)\n\nLoad (or train) the tiny pretrained model, feed it a single front "
           "view, and look at the reconstructed points and at novel views splatted from its Gaussians next to "
           "ground truth rendered by the envs ray caster."),
    ("code", INSTALL),
    ("code", '''import json, os
import jax, jax.numpy as jnp, numpy as np
import matplotlib.pyplot as plt
from envs import cameras, episodes
from gem3d_jax import geometry as geo
from gem3d_jax.pretrain import data as pdata, evaluate, train as ptrain

art = os.environ.get("GEM3D_TINY_ARTIFACTS")
workdir = os.path.join(art, "pretrain") if art else "runs/pretrain_tiny"
if not os.path.exists(os.path.join(workdir, "export", "params.npz")):
    from experiments import pretrain
    pretrain.main(["--workdir", workdir, "--no-eval"])   # collects its own episodes, ~minutes on CPU
run, model = ptrain.restore_model(workdir)
print(run.method, run.preset, "D =", run.model.D, "stage sizes", run.model.stage_sizes)'''),
    ("code", '''held = pdata.load_frames(run.data, max(run.model.stage_sizes), run.model.bounds_array(), split="heldout")
i = 0
F = evaluate.FRONT_VIEW
rgb = jnp.asarray(held.rgb[i:i+1, F], jnp.float32) / 255
depth = jnp.asarray(held.depth[i:i+1, F], jnp.float32) * episodes.DEPTH_SCALE
pts, valid = jax.vmap(geo.backproject)(depth, jnp.asarray(held.K[i:i+1, F]), jnp.asarray(held.cam2world[i:i+1, F]))
pred, mask, gauss = jax.jit(lambda r, p, v: evaluate.predict(model, run, r, p, v))(rgb, pts, valid)
plt.imshow(np.asarray(rgb[0])); plt.title("the single input view (front)"); plt.axis("off"); plt.show()'''),
    ("code", '''P = np.asarray(pred[0])[np.asarray(mask[0])]
G = held.gt[i][held.gt_mask[i]]
fig = plt.figure(figsize=(10, 4.5))
for k, (X, t) in enumerate([(P, "predicted points"), (G, "fused multi-view ground truth")]):
    ax = fig.add_subplot(1, 2, k + 1, projection="3d"); ax.scatter(X[:, 0], X[:, 1], X[:, 2], s=1, c=X[:, 2])
    ax.set_title(t)
plt.show()
print("Chamfer-L2 (m^2):", float(geo.chamfer_l2(jnp.asarray(P), jnp.asarray(G))))'''),
    ("code", '''import envs
from gem3d_jax import metrics
hs = held.rgb.shape[2]
rig = cameras.novel_rig(hs, hs, 18)
render = ptrain.render_fn_for(run)
g0 = jax.tree.map(lambda a: a[0], gauss)
ours = np.asarray(render(g0, rig, hs, hs, run.model.loss.background).rgb)
env = envs.load(held.tasks[i])
gt = np.asarray(env.render_qpos(jnp.asarray(held.qpos[i]), rig, hs, hs, jnp.asarray(held.rgba[i])).rgb)
fig, ax = plt.subplots(2, 6, figsize=(12, 4.2))
for v in range(6):
    ax[0, v].imshow(np.clip(ours[3 * v], 0, 1)); ax[0, v].set_title(f"novel {3*v}: splatted", fontsize=8)
    ax[1, v].imshow(gt[3 * v]); ax[1, v].set_title("ground truth", fontsize=8)
for a in ax.ravel(): a.axis("off")
plt.show()
print("PSNR over the 18 novel views:", float(jnp.mean(metrics.psnr(jnp.asarray(ours), jnp.asarray(gt)))))'''),
], "notebooks/02_pretrain.ipynb")

nb([
    ("md", "# 03 · The GEM3D policy (tiny)\n\nTrain (or load) a tiny distilled policy on `meat_on_grill`, roll it "
           "out in the batched MJX world from four of its demonstrations' initial layouts (env seed 0), at the "
           "train view and with the camera turned 60 degrees about the robot, and look at the frames. The tiny policy "
           "reproduces its demonstrations at the train view; on new layouts it succeeds 20-30% of the time, and the "
           "presets that generalise are `tiny20` (CPU, ~1 h) and `small` (GPU, minutes)."),
    ("code", INSTALL),
    ("code", '''import os
import numpy as np
import matplotlib.pyplot as plt
import envs
from gem3d_jax import evaluation
from gem3d_jax.policy.agent import Agent

art = os.environ.get("GEM3D_TINY_ARTIFACTS")
workdir = os.path.join(art, "policy") if art else "runs/policy_tiny_meat_on_grill_multi_step"
if not os.path.exists(os.path.join(workdir, "config.json")):
    from experiments import policy
    policy.main(["--task", "meat_on_grill", "--workdir", workdir, "--no-eval"])  # collects, pretrains, trains
agent = Agent.load(workdir)
print("policy", agent.cfg.distill, "D =", agent.cfg.D, "checkpoint step", agent.step)'''),
    ("code", '''env = envs.load("meat_on_grill")
H = agent.run.collect.height
res = {}
for shift in ("none", 60.0):  # seed 0, episodes 0-3: layouts the demonstrations were collected from (5 keyframes each)
    res[shift] = evaluation.run_episodes(env, agent, task="meat_on_grill", instruction_of=env.instruction,
                                         num_episodes=4, shift=shift, height=H, width=H, max_keyframes=5,
                                         batch_size=4, seed=0, show=2)
    r = res[shift]
    print(f"shift {shift}: success {r.rate:.2f} {r.interval}, azimuths {np.round(r.azimuths, 1)}")'''),
    ("code", '''for shift, r in res.items():
    fr = r.frames
    fig, ax = plt.subplots(fr.shape[0], fr.shape[1], figsize=(2 * fr.shape[1], 2 * fr.shape[0]), squeeze=False)
    for i in range(fr.shape[0]):
        for t in range(fr.shape[1]):
            ax[i, t].imshow(fr[i, t]); ax[i, t].axis("off")
    fig.suptitle(f"policy camera, shift = {shift}"); plt.show()'''),
], "notebooks/03_policy.ipynb")
if "--execute" in sys.argv:
    art = sys.argv[sys.argv.index("--execute") + 1]
    for p in PATHS:
        execute(p, art)
print("ok")
