"""A short, readable training loop on `vector_env`: a linear softmax
policy over each depot's features, trained by policy gradient on the
reward each decision earns (paid with the vehicle's next observation).
numpy only.

    SKYFLEET_BIN_DIR=target/release .venv/bin/python examples/python-train/train.py
"""

import numpy as np

import skyfleet

WORLDS, UPDATES, STEPS_PER_UPDATE, LR = 64, 30, 50, 0.5
rng = np.random.default_rng(0)


def depot_features(obs):
    """(rows, depots, 5): distance, holds a payload the vehicle can carry,
    in view, arrival rate, payload size; masked depots get -inf logits."""
    ego = obs["vehicle_features"][:, 0]
    depots = obs["depot_features"]
    dist = np.hypot(depots[:, :, 0] - ego[:, None, 2], depots[:, :, 1] - ego[:, None, 3])
    rows = np.arange(len(ego))[:, None]
    has = obs["has"].astype(np.int64)
    valid = np.arange(has.shape[1])[None, :] < obs["n_has"][:, None]
    size = np.take_along_axis(obs["payload_features"][:, :, 3], has[:, :, 0], axis=1)
    ok = valid & (size <= ego[:, None, 4] + 1e-6)
    carriable = np.zeros(dist.shape)
    carriable[np.broadcast_to(rows, ok.shape)[ok], has[:, :, 1][ok]] = 1.0
    return np.stack([dist, carriable, obs["depot_in_view"], depots[:, :, 2], depots[:, :, 3]], axis=-1)


def policy(theta, feats, mask):
    logits = np.where(mask > 0, feats @ theta, -np.inf)
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    return p / p.sum(axis=1, keepdims=True)


theta = np.zeros(5)
# pipeline=True: the daemon steps one shard of worlds while this loop answers the other.
venv = skyfleet.vector_env(num_worlds=WORLDS, preset="train-oneshot", seed=0, pipeline=True)
batch = venv.reset()
waiting = {}  # (world, vehicle) -> (features, mask, action) of its last decision
for update in range(UPDATES):
    grads, rewards = [], []
    for _ in range(STEPS_PER_UPDATE):
        # The reward of each vehicle's previous decision arrives now.
        for i, key in enumerate(zip(batch.world.tolist(), batch.vehicle.tolist())):
            if key in waiting and batch.decision[i] > 0:
                grads.append(waiting.pop(key))
                rewards.append(float(batch.reward[i]))
        for end in batch.ended:
            key = (int(end["world"]), int(end["vehicle"]))
            if key in waiting:
                grads.append(waiting.pop(key))
                rewards.append(float(end["final_reward"]))
        feats = depot_features(batch.obs)
        mask = batch.action_mask
        p = policy(theta, feats, mask)
        actions = np.array([rng.choice(len(row), p=row) for row in p])
        for i, key in enumerate(zip(batch.world.tolist(), batch.vehicle.tolist())):
            # d log pi(a) / d theta = phi(a) - E_pi[phi]
            waiting[key] = feats[i, actions[i]] - p[i] @ feats[i]
        batch = venv.step(actions)
    r = np.array(rewards)
    advantage = (r - r.mean()) / (r.std() + 1e-8)
    theta += LR * (np.array(grads) * advantage[:, None]).mean(axis=0)
    print(f"update {update:2d}: mean reward a decision {r.mean():6.2f}  theta {np.round(theta, 2)}")
venv.close()
