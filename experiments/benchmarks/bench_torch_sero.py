"""SeRO's retraining step in eager PyTorch, laid out as SeRO's public code runs it (one env,
one update of batch 256 per env step), timed on this machine: the anchor a user would run
instead of ours. Written anew from what SeRO's code does; none of its code is copied.

    python3 experiments/benchmarks/bench_torch_sero.py --out $OUT/torch_sero.json        # a GPU
    python experiments/benchmarks/bench_torch_sero.py --iterations 20 --rounds 2 --out /tmp/t.json

Variants, each timed as the median of `--rounds` loops of `--iterations` (a GPU synchronised
before each clock read):
- `sac_update`: one SAC update (twin Q, dropout actor, alpha), the batch already on the device;
- `sero_update`: the same with SeRO's r_aux (stored u(s')) and UPC (frozen actor's sample);
- `sero_update_as_shipped`: `sero_update` with the batch drawn as SeRO's buffer draws it (a
  list of per-step numpy tuples: random.sample, np.stack, a host-to-device copy per field) and
  under autograd anomaly detection, which SeRO's update switches on;
- `sero_env_step`: one whole retraining env step: u(s) with the frozen actor (30 dropout passes
  over one state), an action, `--n-frames` native MuJoCo steps of our sero Ant (`--env` model),
  u(s'), the buffer push and one `sero_update_as_shipped`.
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import random
import statistics
import time

import numpy as np

VARIANTS = ("sac_update", "sero_update", "sero_update_as_shipped", "sero_env_step")
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def build(torch, obs_size: int, action_size: int, hidden: int, dropout: float):
    """SeRO's dropout actor and twin critic as torch modules."""
    nn = torch.nn

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.l1, self.l2 = nn.Linear(obs_size, hidden), nn.Linear(hidden, hidden)
            self.mean, self.log_std = nn.Linear(hidden, action_size), nn.Linear(hidden, action_size)
            self.drop = nn.Dropout(dropout)

        def trunk(self, s):
            return self.drop(torch.relu(self.l2(self.drop(torch.relu(self.l1(s))))))

        def dist(self, s):
            h = self.trunk(s)
            log_std = self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
            return torch.distributions.Normal(self.mean(h), log_std.exp())

        @staticmethod
        def squashed_log_prob(d, x, a):
            """log-probability of a = tanh(x) for x drawn from `d`."""
            return (d.log_prob(x) - torch.log(1 - a.pow(2) + 1e-6)).sum(-1, keepdim=True)

        def forward(self, s):
            """A tanh-squashed sample and its log-probability."""
            d = self.dist(s)
            x = d.rsample()
            a = torch.tanh(x)
            return a, self.squashed_log_prob(d, x, a)

        def log_prob(self, s, a):
            """log pi(a | s) of a given squashed action."""
            a = a.clamp(-1 + 1e-6, 1 - 1e-6)
            return self.squashed_log_prob(self.dist(s), torch.atanh(a), a)

        @torch.no_grad()
        def uncertainty(self, s, var_max, num_passes: int):
            """u(s): the last hidden layer's MC-dropout variance over `num_passes`, a loop of
            passes as SeRO computes it, normalised by var_max and weighted."""
            total = square = 0
            for _ in range(num_passes):
                h = self.trunk(s)
                total, square = total + h, square + h.square()
            var = (square - total.square() / num_passes) / (num_passes - 1)
            v = var / (var_max + 1e-10)
            w = v / (v.sum(-1, keepdim=True) + 1e-10)
            return (v * w).sum(-1, keepdim=True).clamp(0.0, 1.0)

    class Critic(nn.Module):
        def __init__(self):
            super().__init__()

            def mlp():
                return nn.Sequential(nn.Linear(obs_size + action_size, hidden), nn.ReLU(),
                                     nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
            self.q1, self.q2 = mlp(), mlp()

        def forward(self, s, a):
            x = torch.cat([s, a], -1)
            return self.q1(x), self.q2(x)

    return Actor, Critic


class Sero:
    """The learner's state and its update, as SeRO's retraining phase holds them."""

    def __init__(self, torch, a, device):
        Actor, Critic = build(torch, a.obs_size, a.action_size, a.hidden, a.dropout)
        self.torch, self.a = torch, a
        self.actor, self.frozen = Actor().to(device), Actor().to(device)
        self.frozen.load_state_dict(self.actor.state_dict())
        self.critic, self.target = Critic().to(device), Critic().to(device)
        self.target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.zeros(1, device=device, requires_grad=True)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=3e-5)
        self.var_max = torch.full((a.hidden,), 1e-2, device=device)
        self.target_entropy = -float(a.action_size)

    def update(self, s, u, act, r, s2, u2, mask, sero: bool):
        torch, a = self.torch, self.a
        alpha = self.log_alpha.exp().detach()
        if sero:
            r = r + a.aux_coef * -torch.where(r == 0, u2, torch.zeros_like(u2))
        with torch.no_grad():
            a2, logp2 = self.actor(s2)
            q1t, q2t = self.target(s2, a2)
            y = r + mask * a.gamma * (torch.min(q1t, q2t) - alpha * logp2)
        q1, q2 = self.critic(s, act)
        loss_q = torch.nn.functional.mse_loss(q1, y) + torch.nn.functional.mse_loss(q2, y)
        self.opt_critic.zero_grad()
        loss_q.backward()
        self.opt_critic.step()
        pi, logp = self.actor(s)
        q1p, q2p = self.critic(s, pi)
        loss_pi = alpha * logp - torch.min(q1p, q2p)
        if sero:
            with torch.no_grad():
                a_orig, _ = self.frozen(s)
            loss_pi = loss_pi + (1 - u) * -a.consol_coef * self.actor.log_prob(s, a_orig)
        self.opt_actor.zero_grad()
        loss_pi.mean().backward()
        self.opt_actor.step()
        loss_alpha = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for tp, p in zip(self.target.parameters(), self.critic.parameters()):
                tp.data.copy_(tp.data * (1 - a.tau) + p.data * a.tau)


def native_model(env_name: str):
    """Our sero model of `env_name` in native MuJoCo, at the env's recovery spawn pose."""
    import jax
    import mujoco

    from srlar_jax import envs

    env = envs.make(env_name, "recover")
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.recovery_reset(jax.random.PRNGKey(0))[0], np.float64)
    mujoco.mj_forward(m, d)
    return mujoco, m, d


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--obs-size", type=int, default=111, help="SeRO's Ant: 27 + 84 contact zeros")
    p.add_argument("--action-size", type=int, default=8)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--num-passes", type=int, default=30)
    p.add_argument("--aux-coef", type=float, default=1.0)
    p.add_argument("--consol-coef", type=float, default=0.1)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--buffer", type=int, default=20_000, help="transitions in the replay list")
    p.add_argument("--env", default="ant", help="task whose sero model sero_env_step steps")
    p.add_argument("--n-frames", type=int, default=5, help="MuJoCo steps per env step")
    p.add_argument("--iterations", type=int, default=500)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--device", default="auto", help="auto (cuda if present), cuda or cpu")
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args(argv)
    try:
        import torch
    except ImportError:
        p.error("PyTorch is not importable here; run this where `import torch` works")
    device = torch.device("cuda" if a.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if a.device == "auto" else a.device))
    torch.manual_seed(0)
    random.seed(0)
    rng = np.random.default_rng(0)
    agent = Sero(torch, a, device)

    def step_tuple():
        return (rng.standard_normal(a.obs_size).astype(np.float32), rng.random(1).astype(np.float32),
                rng.uniform(-1, 1, a.action_size).astype(np.float32),
                float(rng.random() < 0.5) * rng.standard_normal(), rng.standard_normal(
                    a.obs_size).astype(np.float32), rng.random(1).astype(np.float32), 1.0)

    memory = [step_tuple() for _ in range(a.buffer)]
    fields = [np.stack(f) for f in zip(*memory)]
    on_device = [torch.as_tensor(f, dtype=torch.float32, device=device) for f in fields]
    on_device = [t if t.ndim == 2 else t[:, None] for t in on_device]

    def device_batch():
        i = torch.randint(0, a.buffer, (a.batch,), device=device)
        return [t[i] for t in on_device]

    def shipped_batch():
        out = [torch.FloatTensor(np.stack(f)).to(device) for f in zip(*random.sample(memory, a.batch))]
        return [t if t.ndim == 2 else t.unsqueeze(1) for t in out]

    def shipped_update():
        with torch.autograd.set_detect_anomaly(True):
            agent.update(*shipped_batch(), sero=True)

    sim = native_model(a.env) if "sero_env_step" in a.variants else None
    state = [np.zeros(a.obs_size, np.float32)]

    def env_step():
        mujoco, m, d = sim
        s = torch.FloatTensor(state[0]).to(device).unsqueeze(0)
        u = agent.frozen.uncertainty(s, agent.var_max, a.num_passes).cpu().numpy()[0]
        act, _ = agent.actor(s)
        act = act.detach().cpu().numpy()[0]
        d.ctrl[:] = act[: m.nu]
        for _ in range(a.n_frames):
            mujoco.mj_step(m, d)
        obs = np.zeros(a.obs_size, np.float32)
        qv = np.concatenate([d.qpos[2:], d.qvel])[: a.obs_size]
        obs[: qv.size] = qv
        s2 = torch.FloatTensor(obs).to(device).unsqueeze(0)
        u2 = agent.frozen.uncertainty(s2, agent.var_max, a.num_passes).cpu().numpy()[0]
        memory[random.randrange(a.buffer)] = (state[0], u, act, float(d.qvel[0]), obs, u2, 1.0)
        state[0] = obs
        shipped_update()

    bodies = {"sac_update": lambda: agent.update(*device_batch(), sero=False),
              "sero_update": lambda: agent.update(*device_batch(), sero=True),
              "sero_update_as_shipped": shipped_update, "sero_env_step": env_step}

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    rows = []
    for name in a.variants:
        body = bodies[name]
        for _ in range(max(1, a.iterations // 10)):  # warm-up
            body()
        times = []
        for _ in range(a.rounds):
            sync()
            t0 = time.perf_counter()
            for _ in range(a.iterations):
                body()
            sync()
            times.append((time.perf_counter() - t0) / a.iterations)
        med = statistics.median(times)
        rows.append({"variant": name, "seconds_per_iteration": med, "per_second": 1 / med,
                     "min_s": min(times), "max_s": max(times)})
        print(f"{name:24s} {med * 1e3:8.3f} ms  {1 / med:8.1f} /s", flush=True)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({platform.machine()})"
    out = {"device": card, "torch": torch.__version__, "settings": vars(a) | {"out": str(a.out)},
           "rows": rows}
    from srlar_jax import checkpoint

    checkpoint.write_json(a.out, out)
    print(f"{card}, torch {torch.__version__}; wrote {a.out}")


if __name__ == "__main__":
    main()
