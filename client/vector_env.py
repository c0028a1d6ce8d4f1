"""A Gymnasium vector environment over the batch route: num_envs worlds of one scene on the server,
all stepped by one request per step (gymnasium.vector.VectorEnv).

    from client import Client, ImpulseVectorEnv
    envs = ImpulseVectorEnv(Client(url), "bomb_box", num_envs=64, bodies=[2], param_ranges={"x": (-5, 5)})
    obs, info = envs.reset(seed=1)              # env i draws its launch from seed + i (EnvPool's rule)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

Observations: (num_envs, bodies, 6) float64, each body's x, y, angle, vx, vy, angular velocity.
Actions: (num_envs, len(bodies), 3) in [-1, 1], each controlled body's force x, force y and torque
as fractions of max_force and max_torque, held for `frame_skip` steps. Rewards and terminations
are the user's (`reward_fn(obs, next_obs) -> float`, `terminate_fn(next_obs) -> bool`; default no
reward, and an episode ends only when a world's state stops being finite); episodes are
truncated after `max_episode_steps` actions.

Seeding: reset(seed=s) gives env i its own generator, seeded s + i; resets without a seed draw
from it. Each reset draws the scene's `param_ranges` (uniform) and creates the world afresh;
without ranges every reset is the same state (POST .../reset). Autoreset: NEXT_STEP (Gymnasium's
default: the step after an episode ends resets that env, ignoring its action, reward 0) or
DISABLED (reset(options={"reset_mask": mask}) resets the masked envs; stepping an ended env is
an error). reset_mask works in both modes.
"""
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from client.http import bodies as state_of

MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)


class ImpulseVectorEnv(VectorEnv):
    """num_envs server worlds of `scene`, driven by held forces on `bodies` (indices or names)."""

    def __init__(self, client, scene, num_envs, *, bodies, params=None, param_ranges=None, solver="analytic",
                 max_force=1000.0, max_torque=100.0, frame_skip=1, max_episode_steps=200, reward_fn=None,
                 terminate_fn=None, autoreset_mode=AutoresetMode.NEXT_STEP):
        if autoreset_mode not in MODES:
            raise ValueError(f"autoreset_mode must be one of {', '.join(m.name for m in MODES)}")
        if not bodies:
            raise ValueError("bodies: give the bodies the actions drive (indices or names)")
        self.client = client
        self.scene, self.params, self.solver = scene, dict(params or {}), solver
        self.param_ranges = {k: (float(lo), float(hi)) for k, (lo, hi) in (param_ranges or {}).items()}
        self.num_envs = int(num_envs)
        self.controlled = list(bodies)
        self.max_force, self.max_torque = float(max_force), float(max_torque)
        self.frame_skip, self.max_episode_steps = int(frame_skip), int(max_episode_steps)
        self.reward_fn, self.terminate_fn = reward_fn, terminate_fn
        self.metadata = {"autoreset_mode": autoreset_mode}
        self._worlds = [None] * self.num_envs
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        self._obs = None
        self._elapsed = np.zeros(self.num_envs, np.int64)
        self._ended = np.zeros(self.num_envs, np.bool_)
        # The spaces need the scene's body count: one world made now (env 0's, until its first reset).
        first = self._create(self.params)
        self._worlds[0] = first["world_id"]
        n = first["bodies"]
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (n, 6), np.float64)
        self.single_action_space = spaces.Box(-1.0, 1.0, (len(self.controlled), 3), np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # ---------------------------------------------------------------- the VectorEnv API

    def reset(self, *, seed=None, options=None):
        """Reset every env (or those of options["reset_mask"]); returns (observations, infos)."""
        super().reset(seed=seed)
        mask = np.ones(self.num_envs, np.bool_)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=np.bool_)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},)")
        if seed is not None:
            self._rngs = [np.random.default_rng(seed + i) for i in range(self.num_envs)]
        obs = self._obs.copy() if self._obs is not None else np.zeros(self.observation_space.shape)
        hashes = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(mask):
            answer = self._reset_one(i)
            obs[i] = state_of(answer)
            hashes[i] = answer["state_hash"]
        self._obs = obs
        return obs.copy(), {"state_hash": hashes, "_state_hash": mask.copy()}

    def step(self, actions):
        """One batch request: every env's forces held for frame_skip steps (ended envs reset instead,
        under NEXT_STEP)."""
        actions = np.asarray(actions, dtype=np.float64).reshape(self.action_space.shape)
        restart = self._ended.copy()
        if restart.any() and self.metadata["autoreset_mode"] is AutoresetMode.DISABLED:
            raise RuntimeError("an env whose episode ended is stepped: reset it (options={'reset_mask': ...}) first")
        obs = self._obs.copy()
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, np.bool_)
        truncated = np.zeros(self.num_envs, np.bool_)
        hashes = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(restart):
            answer = self._reset_one(i)
            obs[i], hashes[i] = state_of(answer), answer["state_hash"]
        live = np.flatnonzero(~restart)
        if live.size:
            items = [{"world_id": self._worlds[i], "steps": self.frame_skip, "actions": self._forces(actions[i])}
                     for i in live]
            for i, result in zip(live, self.client.batch(items)):
                if result["status"] != 200:
                    raise RuntimeError(f"env {i}: {result['error']['detail']}")
                answer = result["result"]
                after = state_of(answer)
                rewards[i] = 0.0 if self.reward_fn is None else float(self.reward_fn(self._obs[i], after))
                terminated[i] = not answer["finite"] or bool(self.terminate_fn and self.terminate_fn(after))
                self._elapsed[i] += 1
                truncated[i] = not terminated[i] and self._elapsed[i] >= self.max_episode_steps
                obs[i], hashes[i] = after, answer["state_hash"]
        self._ended = terminated | truncated
        self._obs = obs
        return obs.copy(), rewards, terminated, truncated, {"state_hash": hashes, "_state_hash": hashes != None}  # noqa: E711

    def close_extras(self, **kwargs):
        for world_id in self._worlds:
            if world_id is not None:
                self.client.delete(world_id)
        self._worlds = [None] * self.num_envs

    # ---------------------------------------------------------------- helpers

    def _forces(self, action):
        return [{"body": body, "force": [float(a[0]) * self.max_force, float(a[1]) * self.max_force],
                 "torque": float(a[2]) * self.max_torque} for body, a in zip(self.controlled, action)]

    def _create(self, params):
        return self.client.create(self.scene, params=params or None, solver=self.solver)

    def _reset_one(self, i):
        """Env i back to an initial state: its drawn launch as a new world, or the same one reset."""
        self._elapsed[i] = 0
        self._ended[i] = False
        if not self.param_ranges and self._worlds[i] is not None:
            return self.client.reset(self._worlds[i])
        rng = self._rngs[i]
        params = {**self.params, **{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in self.param_ranges.items()}}
        if self._worlds[i] is not None:
            self.client.delete(self._worlds[i])
        answer = self._create(params)
        self._worlds[i] = answer["world_id"]
        return answer
