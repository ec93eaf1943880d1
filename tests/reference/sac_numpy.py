#!/usr/bin/env python3
"""Independent reference for hdmi's SAC losses (workers/src/sac): from the same weights, batch
and noise, numpy (float64) computes what one update measures before any step, written from
the SAC paper (Haarnoja et al., 2018, with automatic entropy tuning) and rlkit's `SACTrainer`:

    u = mu + exp(clip(log_std, -20, 2)) * eps;   a = tanh(u)
    log_pi = sum(log N(u; mu, sigma) - log(1 - tanh(u)^2))
    alpha_loss = -mean(log_alpha * (log_pi + target_entropy))
    actor_loss = mean(alpha * log_pi - min(Q1, Q2)(s, a))
    y = r + gamma * (1 - terminal) * (min(Q1', Q2')(s', a') - alpha * log_pi')   # target critics
    critic_loss = mean((Q1(s, a_data) - y)^2) + mean((Q2(s, a_data) - y)^2)

Input: a JSON file (`--input`) with `variables` ({name: {shape, values}}: `actor.lK.weight`
(1, in, out), `actor.lK.bias` (1, 1, out), `critic.lK.*` and `target.critic.lK.*` with 2 members,
`log_alpha`), `batch` (obs, actions, rewards, next_obs, terminals), `eps`, `eps_next`, `gamma`,
`target_entropy`. Output: one JSON line with the losses, alpha, mean log_pi and mean min-Q.
"""
import argparse
import json

import numpy as np


def layers(variables, prefix):
    out, k = [], 0
    while f"{prefix}.l{k}.weight" in variables:
        w, b = variables[f"{prefix}.l{k}.weight"], variables[f"{prefix}.l{k}.bias"]
        out.append((w, b))
        k += 1
    return out


def mlp(params, x):
    members = params[0][0].shape[0]
    h = np.broadcast_to(x, (members,) + x.shape)
    for i, (w, b) in enumerate(params):
        h = h @ w + b
        if i < len(params) - 1:
            h = np.maximum(h, 0.0)
    return h


def sample(actor, obs, eps):
    out = mlp(actor, obs)[0]
    n = out.shape[1] // 2
    mu, log_std = out[:, :n], np.clip(out[:, n:], -20.0, 2.0)
    sigma = np.exp(log_std)
    u = mu + sigma * eps
    log_normal = -0.5 * ((u - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
    log_pi = np.sum(log_normal - np.log(1.0 - np.tanh(u) ** 2), axis=1)
    return np.tanh(u), log_pi


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--input", required=True)
    args = ap.parse_args()
    with open(args.input) as f:
        data = json.load(f)
    v = {name: np.array(t["values"], dtype=np.float64).reshape(t["shape"])
         for name, t in data["variables"].items()}
    b = {k: np.array(x, dtype=np.float64) for k, x in data["batch"].items()}
    eps, eps_next = np.array(data["eps"]), np.array(data["eps_next"])
    actor, critic, target = layers(v, "actor"), layers(v, "critic"), layers(v, "target.critic")
    log_alpha = float(v["log_alpha"].reshape(-1)[0])
    alpha = np.exp(log_alpha)

    actions, log_pi = sample(actor, b["obs"], eps)
    alpha_loss = -np.mean(log_alpha * (log_pi + data["target_entropy"]))
    q_new = mlp(critic, np.concatenate([b["obs"], actions], axis=1))[..., 0].min(axis=0)
    actor_loss = np.mean(alpha * log_pi - q_new)
    next_actions, next_log_pi = sample(actor, b["next_obs"], eps_next)
    q_next = mlp(target, np.concatenate([b["next_obs"], next_actions], axis=1))[..., 0].min(axis=0)
    y = b["rewards"] + data["gamma"] * (1.0 - b["terminals"]) * (q_next - alpha * next_log_pi)
    q = mlp(critic, np.concatenate([b["obs"], b["actions"]], axis=1))[..., 0]
    critic_loss = np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2)
    print(json.dumps({"critic": critic_loss, "actor": actor_loss, "alpha_loss": alpha_loss,
                      "alpha": alpha, "log_pi": float(np.mean(log_pi)),
                      "q": float(np.mean(q.min(axis=0)))}))


if __name__ == "__main__":
    main()
