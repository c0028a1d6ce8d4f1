"""The Python client and the Gymnasium vector environment against the real HTTP app: the client's
routes, and the environment through gymnasium.utils.env_checker-style checks (spaces, seeded
resets, deterministic steps, fresh data every call, reset_mask, both autoreset modes) on a few
scenes."""
import socket
import threading
from copy import deepcopy
from itertools import combinations

import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import check_obs, data_shares_objects
from gymnasium.vector import AutoresetMode, VectorEnv

from client import Client, ImpulseVectorEnv, RequestFailed, bodies
from engine import World, load_scene
from service_helpers import service_client

SCENES = [("bomb_box", [2], {"x": (-4.0, 4.0)}), ("bomb_stack", [11], {"x": (-3.0, 3.0)}), ("pendulum", [1], None)]


@pytest.fixture
def api(tmp_path):
    with service_client(tmp_path) as http:
        yield Client(http=http)



def hangs_up_after_reading():
    """A listening socket whose server reads one request and closes without an answer (a shard
    killed mid-request); its URL."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()

    def serve():
        connection, _ = server.accept()
        connection.recv(65536)
        connection.close()
        server.close()

    threading.Thread(target=serve, daemon=True).start()
    return f"http://127.0.0.1:{server.getsockname()[1]}"


def test_a_shard_the_client_cannot_reach_sends_it_through_the_server(api):
    world = api.create("bomb_box", solver="analytic")["world_id"]
    assert api.step(world, 2)["step"] == 2 and api._map == {}  # a single process lists no shards
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()  # nothing listens there: the connection is refused, so nothing was sent
    api._map = {"s7-": f"http://127.0.0.1:{port}"}
    with pytest.raises(RequestFailed) as caught:
        api.step("s7-abc", 1)
    assert caught.value.status == 404 and caught.value.field == "world_id"  # the server's answer
    assert api._map is None and f"http://127.0.0.1:{port}" in api._unreachable  # learned again next time
    # Cut off once the request was sent: it may have happened, so it is not sent again.
    api._map = {"s7-": hangs_up_after_reading()}
    with pytest.raises(RequestFailed) as caught:
        api.step("s7-abc", 1)
    assert caught.value.status == 503 and caught.value.code == "shard_failed"
    assert api._map is None

def test_the_client_drives_saves_branches_and_batches(api):
    world = api.create("bomb_box", solver="analytic")
    kick = [{"body": 2, "impulse": [0.0, 300.0], "point": [0.2, 15.0]}]
    stepped = api.step(world["world_id"], 20, actions=kick)
    direct = World(load_scene("bomb_box"))
    direct.step(0)
    from engine.actions import Actions, drive
    drive(direct, Actions.parse(direct, kick), 20)
    assert bodies(stepped).tobytes() == np.column_stack(
        [direct.pos, direct.angle, direct.vel, direct.angvel]).tobytes()
    snap = api.snapshot(world["world_id"])  # binary: arrays as bytes
    assert isinstance(snap["bodies"]["data"], bytes)
    branches = api.create(snapshot=snap, copies=3)["world_ids"]
    results = api.batch([{"world_id": w, "steps": 10} for w in branches] + [{"world_id": world["world_id"], "steps": 10}])
    assert len({r["result"]["state_hash"] for r in results}) == 1
    with pytest.raises(RequestFailed) as failed:
        api.step(world["world_id"], 1, actions=[{"body": 0, "impulse": [1, 0]}])
    assert failed.value.status == 422 and failed.value.field == "actions[0].body"
    api.delete(world["world_id"])
    with pytest.raises(RequestFailed) as gone:
        api.get(world["world_id"])
    assert gone.value.status == 404


def make(api, scene, controlled, ranges, n=3, **options):
    return ImpulseVectorEnv(api, scene, n, bodies=controlled, param_ranges=ranges, max_episode_steps=4, **options)


@pytest.mark.parametrize("scene, controlled, ranges", SCENES, ids=[s for s, _, _ in SCENES])
def test_the_vector_env_passes_env_checker_style_checks(api, scene, controlled, ranges):
    envs = make(api, scene, controlled, ranges)
    assert isinstance(envs, VectorEnv) and envs.num_envs == 3
    assert envs.observation_space.shape == (3, *envs.single_observation_space.shape)
    assert envs.action_space.shape == (3, len(controlled), 3)

    # Seeded resets repeat; env i follows seed + i; another seed differs (where the scene draws anything).
    obs_1, info_1 = envs.reset(seed=123)
    obs_1 = deepcopy(obs_1)
    rng_1 = deepcopy(envs.unwrapped._np_random)
    check_obs(obs_1, envs.observation_space, "reset")
    obs_2, _ = envs.reset(seed=123)
    assert data_equivalence(obs_1, obs_2, exact=True) and info_1["state_hash"].tolist() == envs.reset(seed=123)[1][
        "state_hash"].tolist()
    assert envs.unwrapped._np_random.bit_generator.state == rng_1.bit_generator.state
    obs_3, _ = envs.reset(seed=456)
    assert envs.unwrapped._np_random.bit_generator.state != rng_1.bit_generator.state
    if ranges:
        assert not data_equivalence(obs_1, obs_3)
        assert len({row.tobytes() for row in obs_1}) == 3  # each env its own draw

    # Steps are deterministic given the seed and the actions, and within the spaces.
    envs.action_space.seed(7)
    actions = envs.action_space.sample()
    envs.reset(seed=123)
    first = deepcopy(envs.step(actions))
    envs.reset(seed=123)
    again = envs.step(actions)
    for a, b in zip(first, again):
        assert data_equivalence(a, b, exact=True)
    obs, rewards, terminated, truncated, infos = again
    check_obs(obs, envs.observation_space, "step")
    assert rewards.shape == terminated.shape == truncated.shape == (3,) and not truncated.any()

    # Every call returns new data (a user keeps what it was given).
    calls = [envs.reset(seed=1)]
    for _ in range(2):
        o, _, _, _, i = envs.step(envs.action_space.sample())
        calls.append((o, i))
    calls.append(envs.reset(seed=1))
    for (o1, i1), (o2, i2) in combinations(calls, 2):
        assert not data_shares_objects(o1, o2) and not data_shares_objects(i1, i2)
    envs.close()
    envs.close()  # twice is allowed


def test_reset_mask_resets_only_the_masked_envs(api):
    envs = make(api, "bomb_box", [2], {"x": (-4.0, 4.0)})
    start, _ = envs.reset(seed=5)
    moved, *_ = envs.step(np.ones(envs.action_space.shape))
    obs, info = envs.reset(options={"reset_mask": np.array([True, False, True])})
    assert data_equivalence(obs[1], moved[1], exact=True) and not data_equivalence(obs[0], moved[0])
    assert info["_state_hash"].tolist() == [True, False, True]
    with pytest.raises(ValueError):
        envs.reset(options={"reset_mask": [True]})
    envs.close()


def test_autoreset_next_step_and_disabled(api):
    envs = make(api, "pendulum", [1], None, n=2, max_force=50.0)
    start, _ = envs.reset(seed=0)
    for k in range(4):
        obs, rewards, terminated, truncated, _ = envs.step(np.zeros(envs.action_space.shape))
    assert truncated.all() and not terminated.any()  # max_episode_steps = 4
    obs, rewards, terminated, truncated, _ = envs.step(np.ones(envs.action_space.shape))
    assert data_equivalence(obs, start, exact=True) and not rewards.any() and not (terminated | truncated).any()
    envs.close()

    off = make(api, "pendulum", [1], None, n=2, autoreset_mode=AutoresetMode.DISABLED)
    off.reset(seed=0)
    for _ in range(4):
        off.step(np.zeros(off.action_space.shape))
    with pytest.raises(RuntimeError):
        off.step(np.zeros(off.action_space.shape))
    off.reset(options={"reset_mask": np.array([True, True])})
    off.step(np.zeros(off.action_space.shape))
    off.close()


def test_rewards_and_terminations_are_the_users(api):
    def height(before, after):
        return float(after[2, 1] - before[2, 1])

    envs = make(api, "bomb_box", [2], None, n=2, reward_fn=height, terminate_fn=lambda obs: obs[2, 1] < 14.0,
                max_force=1e5)
    envs.reset(seed=0)
    up = np.zeros(envs.action_space.shape)
    up[0, 0, 1] = 1.0  # env 0 pushes its bomb up; env 1's falls
    _, rewards, terminated, _, _ = envs.step(up)
    assert rewards[0] > 0 > rewards[1]
    ended = terminated.copy()
    for _ in range(2):
        _, _, terminated, _, _ = envs.step(up)
        ended |= terminated
    assert ended.tolist() == [False, True]
    envs.close()
