"""The greedy baseline written against PettingZoo's ParallelEnv API.

    SKYFLEET_BIN_DIR=target/release .venv/bin/python examples/python-train/greedy_pettingzoo.py

Prints each episode's fleet reward and, at the end, the daemon's report:
the figures `skyfleet eval --policy greedy --preset train-oneshot --episodes 5`
prints for the same seed.
"""

import numpy as np

import skyfleet


def greedy(obs):
    """Nearest depot holding a payload this vehicle can carry, else the
    nearest out of view, else the nearest (ties to the lower id)."""
    ego = obs["vehicle_features"][0]
    x, y, cap = float(ego[2]), float(ego[3]), round(float(ego[4]) * 3)
    depots = obs["depot_features"].astype(np.float64)
    d2 = (depots[:, 0] - x) ** 2 + (depots[:, 1] - y) ** 2
    carriable = np.zeros(len(depots), dtype=bool)
    for p, d in obs["has"][: int(obs["n_has"])]:
        if round(float(obs["payload_features"][p, 3]) * 3) <= cap:
            carriable[d] = True
    for keep in (carriable, obs["depot_in_view"] == 0, np.ones(len(depots), dtype=bool)):
        if keep.any():
            return int(np.argmin(np.where(keep, d2, np.inf)))


env = skyfleet.parallel_env(preset="train-oneshot", seed=0, episodes=5)
for episode in range(5):
    observations, infos = env.reset()
    total = 0.0
    while env.agents:
        actions = {agent: greedy(obs) for agent, obs in observations.items()}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        total += sum(rewards.values())
    print(f"episode {episode}: fleet reward {total:.2f}")
report = env.result["report"]
print(f"daemon's report: fleet reward {report['fleet_reward']['mean']:.4f} +- {report['fleet_reward']['std']:.4f}, delivered {report['delivered']}")
env.close()
