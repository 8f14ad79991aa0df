"""200 updates of SAC's learner on random-action Hopper-v5 transitions, with offpolicy's SACLoss
and with TorchRL's through ``loss=``, from the same networks and the same batches: the critic's
TD loss and how far its weights move. Run from the repository root:
``python docs/results/fused-adam-layout-2026-12-24/critic_drift.py``."""

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from collectors.envs import inspect_env
from pipeline.builder import make_learner, make_loss
from pipeline.config import compose

torch.set_num_threads(1)
env = gym.make("Hopper-v5")
rng = np.random.default_rng(0)
obs, _ = env.reset(seed=0)
transitions = []
for _ in range(4000):
    action = rng.uniform(-1, 1, 3).astype(np.float32)
    next_obs, reward, terminated, truncated, _ = env.step(action)
    transitions.append((obs, action, reward, next_obs, terminated, terminated or truncated, truncated))
    obs = env.reset()[0] if terminated or truncated else next_obs


def batch(rows):
    column = lambda i: torch.as_tensor(np.stack([transitions[j][i] for j in rows]), dtype=torch.float32)
    flag = lambda i: torch.as_tensor(np.array([transitions[j][i] for j in rows]))[:, None]
    nxt = TensorDict(observation=column(3), reward=column(2)[:, None], terminated=flag(4), done=flag(5),
                     truncated=flag(6), batch_size=[len(rows)])
    return TensorDict(observation=column(0), action=column(1), next=nxt, batch_size=[len(rows)])


def critic_weights(loss):
    return torch.cat([v.detach().flatten() for _, v in sorted(loss.qvalue_network_params.items(True, True))])


for name, overrides in (("offpolicy's SACLoss", []), ("TorchRL's SACLoss", ["loss=torchrl.objectives:SACLoss"])):
    cfg = compose(["env=Hopper-v5", "compile=false", *overrides])
    torch.manual_seed(0)
    loss = make_loss(cfg, inspect_env(cfg.env))
    learner = make_learner(cfg, loss)
    start, draws, td_loss = critic_weights(loss).clone(), np.random.default_rng(1), []
    for step in range(200):
        torch.manual_seed(step)
        td_loss.append(learner.update(batch(draws.integers(0, len(transitions), 256)))["loss_qvalue"].item())
    print(f"{name}: TD loss, mean of updates 1-50, 51-100, 101-150, 151-200:",
          [round(float(np.mean(td_loss[i:i + 50])), 3) for i in range(0, 200, 50)],
          f"critic weights moved {(critic_weights(loss) - start).abs().mean().item():.4f} on average")
