"""SAC: it learns a small control problem, and the fast learner computes what the plain one does."""

import numpy as np
import pytest
import torch

from cantabile_core.rl import hardware, layers, learner_state, sac, speed


class PointMass:
    """1-D point mass: state (x, v), action = force in [-1, 1], reward -x^2 - 0.1 u^2.

    Episodes of 50 steps from x0 ~ U[-1, 1]; a good policy drives x to 0 (return > -5),
    a random or zero policy stays near -17 (x drifts and is never corrected).
    """

    dt, horizon = 0.1, 50

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        self.t = 0
        self.state = np.array([self.rng.uniform(-1, 1), 0.0], dtype=np.float32)
        return self.state.copy()

    def step(self, u):
        x, v = self.state
        u = float(np.clip(u[0], -1, 1))
        v = v + self.dt * u
        x = x + self.dt * v
        self.state = np.array([x, v], dtype=np.float32)
        self.t += 1
        return self.state.copy(), -(x**2) - 0.1 * u**2, self.t >= self.horizon


def run_episode(env, learner, deterministic=True):
    obs, total, done = env.reset(), 0.0, False
    while not done:
        obs, r, done = env.step(learner.act(obs, deterministic))
        total += r
    return total


def test_sac_learns_point_mass():
    torch.manual_seed(0)
    config = sac.SACConfig(hidden_dim=64, batch_size=128, discount=0.95, warmup_steps=500, critic_layer_norm=True)
    # The learner as the trainer builds it here: bf16 only where the CPU has it (emulated,
    # an update costs about three times an fp32 one on this small network).
    options = speed.LearnerOptions(bf16=hardware.native_bf16(torch.device("cpu")))
    learner = sac.SACLearner(2, 1, [-1.0], [1.0], config, options, seed=0)
    env = PointMass(0)
    eval_env = PointMass(123)
    before = np.mean([run_episode(eval_env, learner) for _ in range(5)])
    obs_buf, act_buf, rew_buf, next_buf, term_buf = [], [], [], [], []
    obs = env.reset()
    rng = np.random.default_rng(0)
    for step in range(3000):
        a = rng.uniform(-1, 1, 1).astype(np.float32) if step < config.warmup_steps else learner.act(obs, False)
        next_obs, r, done = env.step(a)
        obs_buf.append(obs); act_buf.append(a); rew_buf.append(r); next_buf.append(next_obs); term_buf.append(0.0)
        obs = env.reset() if done else next_obs
        if step >= config.warmup_steps:
            idx = rng.integers(0, len(obs_buf), config.batch_size)
            t = lambda xs: torch.as_tensor(np.asarray(xs)[idx], dtype=torch.float32)
            learner.update(sac.Batch(t(obs_buf), t(act_buf), t(rew_buf), config.discount * (1 - t(term_buf)), t(next_buf)))
    after = np.mean([run_episode(eval_env, learner) for _ in range(5)])
    assert after > -5.0, f"SAC did not learn the point mass: return {before:.1f} -> {after:.1f}"
    assert after > before + 5.0


def _random_batch(obs_dim, act_dim, sparse, batch=64, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(batch, obs_dim)).astype(np.float32)
    obs[:, sparse] = (rng.random((batch, len(sparse))) < 0.05) * rng.integers(1, 128, (batch, len(sparse))) / 127
    nxt = obs.copy()
    nxt[:, sparse] = np.roll(obs[:, sparse], 1, axis=1)
    t = lambda x: torch.as_tensor(x, dtype=torch.float32)
    return sac.Batch(t(obs), t(rng.uniform(-1, 1, (batch, act_dim))), t(rng.normal(size=batch)), torch.full((batch,), 0.8), t(nxt))


@pytest.mark.parametrize("bf16,compiled", [(False, False), (True, False), (False, True), (True, True)])
def test_fast_learner_matches_plain(bf16, compiled):
    obs_dim, act_dim, sparse = 40, 5, list(range(0, 30))
    fast = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim),
                          options=speed.LearnerOptions(bf16=bf16, compile=compiled), sparse_columns=sparse, seed=1)
    plain = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim),
                           options=speed.LearnerOptions.plain(), sparse_columns=sparse, seed=2)
    for a, b in ((fast.actor, plain.actor), (fast.critic, plain.critic), (fast.target_critic, plain.target_critic)):
        layers.copy_weights(a, b)
    batch = _random_batch(obs_dim, act_dim, sparse)
    tol = 5e-2 if bf16 else 1e-5
    with torch.no_grad():
        q_fast = fast.critic(fast.inputs(batch.obs), batch.action)
        q_plain = plain.critic(batch.obs, batch.action)
        if not bf16:
            assert torch.allclose(q_fast, q_plain, atol=tol)
            assert torch.allclose(fast.actor.mean_action(fast.inputs(batch.obs)), plain.actor.mean_action(batch.obs), atol=tol)
    # The same update (same noise) moves both to the same weights. Compiled code draws its
    # noise with its own generator unless told to fall back to eager's, as here.
    import torch._inductor.config as inductor_config
    for _ in range(3):
        torch.manual_seed(7)
        with inductor_config.patch(fallback_random=True):
            loss_fast = fast.update(batch)
        torch.manual_seed(7)
        loss_plain = plain.update(batch)
        for key in ("losses/qf_loss", "losses/actor_loss", "losses/alpha"):
            assert loss_fast[key] == pytest.approx(loss_plain[key], rel=tol, abs=tol), key
    exported = layers.export_actor_state(fast.actor)
    reference = layers.export_actor_state(plain.actor)
    for k in reference:
        assert torch.allclose(exported[k], reference[k], atol=tol * 0.1 + 1e-4), k


def test_tanh_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    actor = sac.Actor(3, 2, [-2.0, 0.0], [2.0, 1.0], sac.SACConfig(hidden_dim=16))
    obs = torch.randn(4000, 3)
    mu, log_std = actor.distribution(obs[:1])
    action, log_prob = actor.sample(obs[:1].expand(4000, 3))
    assert torch.all(action[:, 0].abs() <= 2.0) and torch.all((action[:, 1] >= 0) & (action[:, 1] <= 1))
    # log prob of the squashed sample, computed independently through torch.distributions
    base = torch.distributions.Normal(mu[0], log_std[0].exp())
    transform = torch.distributions.transforms.ComposeTransform([
        torch.distributions.transforms.TanhTransform(),
        torch.distributions.transforms.AffineTransform(actor.center, actor.scale),
    ])
    dist = torch.distributions.TransformedDistribution(base, transform)
    inner = ((action - actor.center) / actor.scale).clamp(-0.999, 0.999)
    expected = dist.log_prob(inner * actor.scale + actor.center).sum(-1)
    close = inner.abs().max(-1).values < 0.99
    assert torch.allclose(log_prob[close], expected[close], atol=1e-2)


def _trained_learner(options, sparse, seed=1, updates=2):
    obs_dim, act_dim = 40, 5
    learner = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), options=options,
                             sparse_columns=sparse, seed=seed)
    for i in range(updates):
        torch.manual_seed(100 + i)
        learner.update(_random_batch(obs_dim, act_dim, sparse, seed=i))
    return learner


def _legacy_state(learner):
    """The learner state as runs before the layout-free format wrote it: networks in
    their own layout, optimiser moments by parameter index."""
    out = {}
    for prefix, module in (("actor", learner.actor), ("critic", learner.critic), ("target_critic", learner.target_critic)):
        out.update({f"{prefix}.{k}": v for k, v in module.state_dict().items()})
    out["log_alpha"] = learner.log_alpha.detach().reshape(1)
    for name, opt in learner.optimizers.items():
        for idx, st in opt.state_dict()["state"].items():
            # the temperature's moments and step were 1-element vectors then, as in the
            # legacy states of real runs (e.g. a clair_de_lune run saved at 125k steps)
            out.update({f"optim.{name}.{idx}.{k}": (v.reshape(1) if name == "alpha" else v).clone() for k, v in st.items()})
    out["updates"] = torch.tensor([learner.updates])
    return out


@pytest.mark.parametrize("source_sparse", [True, False])
def test_learner_state_resumes_across_first_layer_layouts(source_sparse):
    """A state saved by the sparse (eager) learner resumes in the dense (compiled) one and
    back: the same weights, the same Adam moments, hence the same next update."""
    sparse = list(range(0, 30))
    fp32 = dict(bf16=False)
    source = _trained_learner(speed.LearnerOptions(sparse_first_layer=source_sparse, **fp32), sparse)
    target = _trained_learner(speed.LearnerOptions(sparse_first_layer=not source_sparse, **fp32), sparse, seed=5, updates=0)
    assert (source.split is None) != (target.split is None)
    learner_state.load_state_tensors(target, learner_state.state_tensors(source))
    assert target.updates == source.updates == 2
    batch = _random_batch(40, 5, sparse, seed=9)
    losses = []
    for learner in (source, target):
        torch.manual_seed(3)
        losses.append(learner.update(batch))
    for key in ("losses/qf_loss", "losses/actor_loss", "losses/alpha"):
        assert losses[0][key] == pytest.approx(losses[1][key], rel=1e-5, abs=1e-6), key
    for k, v in layers.export_actor_state(source.actor).items():
        assert torch.allclose(v, layers.export_actor_state(target.actor)[k], atol=1e-6), k


def test_legacy_learner_state_still_loads_in_its_own_layout():
    sparse = list(range(0, 30))
    options = speed.LearnerOptions(bf16=False)
    source = _trained_learner(options, sparse)
    legacy = _legacy_state(source)
    assert learner_state.is_legacy_state(legacy) and not learner_state.is_legacy_state(learner_state.state_tensors(source))
    target = _trained_learner(options, sparse, seed=5, updates=0)
    learner_state.load_state_tensors(target, legacy)
    a, b = learner_state.state_tensors(source), learner_state.state_tensors(target)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    batch = _random_batch(40, 5, sparse, seed=9)  # and it trains on: every moment has its parameter's shape
    losses = []
    for learner in (source, target):
        torch.manual_seed(3)
        losses.append(learner.update(batch))
    assert losses[0] == losses[1]


def test_sparse_learner_acts_on_plain_observations():
    obs_dim, act_dim, sparse = 40, 5, list(range(0, 30))
    learner = _trained_learner(speed.LearnerOptions(bf16=False), sparse, updates=0)
    plain = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), options=speed.LearnerOptions.plain(), seed=2)
    layers.copy_weights(learner.actor, plain.actor)
    obs = _random_batch(obs_dim, act_dim, sparse).obs[0].numpy()
    assert np.allclose(learner.act(obs, deterministic=True), plain.act(obs, deterministic=True), atol=1e-5)


def test_native_bf16_reads_the_cpu_flags(tmp_path):
    """bf16 pays only where the CPU multiplies in it (AMX or AVX512-BF16); a Skylake Xeon
    emulates it at twice the fp32 cost, so the flags decide."""
    head = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\n"
    skylake, sapphire = tmp_path / "skylake", tmp_path / "sapphire"
    skylake.write_text(head + "flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512vl\n\nprocessor\t: 1\nflags\t\t: amx_bf16\n")
    sapphire.write_text(head + "flags\t\t: fpu avx512f avx512_bf16 amx_bf16 amx_tile\n")
    cpu = torch.device("cpu")
    assert not hardware.native_bf16(cpu, str(skylake))  # only the first processor's flags count
    assert hardware.native_bf16(cpu, str(sapphire))
    assert not hardware.native_bf16(cpu, str(tmp_path / "missing"))
    assert hardware.cpu_info(str(skylake))["model"] == "Intel(R) Xeon(R) Processor @ 2.00GHz"
