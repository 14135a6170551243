"""stack_blocks' expert, oracle agent (D = 32) and random keyframes on the CPU MuJoCo reference (envs.cpu_reference),
on the episodes experiments.expert_success draws (variation i % 60, key fold_in(fold_in(key(0), task index), i)).

    python -m benchmarks.blocks_cpu_reference 60 24     # 60 expert + 60 oracle episodes, 24 random ones

The route for stack_blocks while its MJX ``execute`` hangs on XLA:CPU at batch >= 8 (results/expert_success_part2.md).
"""
import sys, time, jax, jax.numpy as jnp, numpy as np
from envs import tasks, cpu_reference, workspace
from envs.tasks.expert import random_keyframes
from gem3d_jax.policy.agent import OracleAgent
name = "stack_blocks"; N = int(sys.argv[1]); R = int(sys.argv[2])
env = tasks.load(name)
base = jax.random.fold_in(jax.random.key(0), tasks.ALL_TASKS.index(name))
ids = np.arange(N)
keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(ids))
s0 = jax.jit(jax.vmap(env.reset))(keys, jnp.asarray(ids % env.num_variations, jnp.int32))
kfs = jax.jit(jax.vmap(env.expert_keyframes))(s0)
q = OracleAgent(env, workspace.bounds_array(), 32)._quantise(kfs)
succ = jax.jit(env.success)
one = lambda t, i: jax.tree.map(lambda a: a[i], t)
t0 = time.time(); ok = []; okq = []
for i in range(N):
    ok.append(bool(succ(cpu_reference.run_keyframes(env, one(s0, i), one(kfs, i), hold_s=0.0))))
    okq.append(bool(succ(cpu_reference.run_keyframes(env, one(s0, i), one(q, i), hold_s=0.0))))
rk = jax.random.fold_in(base, 10**6)
rkeys = jax.vmap(lambda i: jax.random.fold_in(rk, i))(jnp.arange(R))
sr = jax.jit(jax.vmap(env.reset))(rkeys, jnp.asarray(np.arange(R) % env.num_variations, jnp.int32))
rkf = jax.vmap(lambda k: random_keyframes(jax.random.fold_in(k, 1), 5))(rkeys)
okr = [bool(succ(cpu_reference.run_keyframes(env, one(sr, i), one(rkf, i), hold_s=0.0))) for i in range(R)]
var = ids % env.num_variations
cnt = 2 + var // 20
print(f"expert {sum(ok)}/{N}; oracle (D=32) {sum(okq)}/{N}; random {sum(okr)}/{R}; "
      f"per count: " + ", ".join(f"{c}: {sum(o for o, cc in zip(ok, cnt) if cc == c)}/{int((cnt == c).sum())}" for c in (2, 3, 4))
      + f"; {time.time() - t0:.0f} s")
