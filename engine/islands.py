"""Sleeping islands: bodies at rest stop costing anything until something disturbs them
(docs/DESIGN.md, sleeping islands)."""
import numba
import numpy as np

AWAKE = -1  # island label of an awake body


@numba.njit(cache=True)
def find_root(parent, i):
    """The root of i's set in a union-find forest (halving the path on the way)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@numba.njit(cache=True)
def join(parent, i, j):
    """Merge the sets of i and j; the lower root stays the root."""
    ri, rj = find_root(parent, i), find_root(parent, j)
    if ri != rj:
        # The lower index is the root, so labels do not depend on link order.
        if ri < rj:
            parent[rj] = ri
        else:
            parent[ri] = rj


@numba.njit(cache=True)
def island_roots(body1, body2, inv_mass):
    """(A,) each arbiter's island of dynamic bodies joined by arbiters, named by its smallest
    dynamic body (static bodies link nothing)."""
    parent = np.arange(inv_mass.shape[0])
    for a in range(body1.shape[0]):
        if inv_mass[body1[a]] != 0.0 and inv_mass[body2[a]] != 0.0:
            join(parent, body1[a], body2[a])
    out = np.empty(body1.shape[0], np.int64)
    for a in range(body1.shape[0]):
        out[a] = find_root(parent, body1[a] if inv_mass[body1[a]] != 0.0 else body2[a])
    return out


@numba.njit(cache=True)
def label_islands(awake, body1, body2, count, joint1, joint2):
    """Island root per awake body (-1 for the others), over touching arbiters and joints."""
    n = awake.shape[0]
    parent = np.arange(n)
    for a in range(body1.shape[0]):
        if count[a] > 0 and awake[body1[a]] and awake[body2[a]]:
            join(parent, body1[a], body2[a])
    for j in range(joint1.shape[0]):
        if awake[joint1[j]] and awake[joint2[j]]:
            join(parent, joint1[j], joint2[j])
    root = np.full(n, AWAKE)
    for i in range(n):
        if awake[i]:
            root[i] = find_root(parent, i)
    return root


@numba.njit(cache=True)
def settle(awake, rest_time, island, vel, angvel, root, dt, linear_speed, angular_speed, sleep_time):
    """Advance rest times and put to sleep every island whose bodies have all rested long
    enough; returns how many bodies fell asleep."""
    n = awake.shape[0]
    lin2 = linear_speed * linear_speed
    for i in range(n):
        if not awake[i]:
            continue
        v2 = vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1]
        if v2 > lin2 or abs(angvel[i]) > angular_speed:
            rest_time[i] = 0.0
        else:
            rest_time[i] += dt
    # An island rests as long as its most restless body.
    island_rest = np.full(n, np.inf)
    for i in range(n):
        if awake[i] and rest_time[i] < island_rest[root[i]]:
            island_rest[root[i]] = rest_time[i]
    fell = 0
    for i in range(n):
        if awake[i] and island_rest[root[i]] >= sleep_time:
            awake[i] = False
            island[i] = root[i]
            vel[i, 0] = 0.0
            vel[i, 1] = 0.0
            angvel[i] = 0.0
            fell += 1
    return fell


@numba.njit(cache=True)
def touched_islands(awake, island, body1, body2, count):
    """Labels of the sleeping islands an awake body touches (may repeat)."""
    out = np.empty(body1.shape[0], np.int64)
    n = 0
    for a in range(body1.shape[0]):
        if count[a] == 0:
            continue
        b1, b2 = body1[a], body2[a]
        if awake[b1] and island[b2] != AWAKE:
            out[n] = island[b2]
            n += 1
        elif awake[b2] and island[b1] != AWAKE:
            out[n] = island[b1]
            n += 1
    return out[:n]


@numba.njit(cache=True)
def disturbed_islands(island, pos, angle, vel, angvel, rest_pos, rest_angle):
    """Labels of sleeping islands with a body whose state differs from the one it slept in."""
    out = np.empty(island.shape[0], np.int64)
    n = 0
    for i in range(island.shape[0]):
        if island[i] == AWAKE:
            continue
        if (pos[i, 0] != rest_pos[i, 0] or pos[i, 1] != rest_pos[i, 1] or angle[i] != rest_angle[i]
                or vel[i, 0] != 0.0 or vel[i, 1] != 0.0 or angvel[i] != 0.0):
            out[n] = island[i]
            n += 1
    return out[:n]


class Sleep:
    """Which bodies sleep, in which island, and since when they have been at rest."""

    def __init__(self, options, dynamic):
        """`options`: the scene's solver options (their sleep_* thresholds); `dynamic`: per body."""
        self.dynamic = np.asarray(dynamic, dtype=np.bool_)
        self.linear_speed = float(options.sleep_linear_speed)
        self.angular_speed = float(options.sleep_angular_speed)
        self.sleep_time = float(options.sleep_time)
        self.reset()

    def reset(self):
        n = self.dynamic.shape[0]
        self.awake = self.dynamic.copy()          # per body; static bodies are never awake
        self.island = np.full(n, AWAKE)           # the sleeping island's label, or AWAKE
        self.rest_time = np.zeros(n)
        self.rest_pos = np.zeros((n, 2))          # the state each sleeping body slept in
        self.rest_angle = np.zeros(n)

    @property
    def any_awake(self):
        return bool(self.awake.any())

    @property
    def sleeping_bodies(self):
        return int(np.count_nonzero(self.island != AWAKE))

    def wake_islands(self, labels):
        """Wake every body of the given islands; returns how many bodies woke."""
        if len(labels) == 0:
            return 0
        woken = np.isin(self.island, labels)
        self.awake |= woken
        self.island[woken] = AWAKE
        self.rest_time[woken] = 0.0
        return int(np.count_nonzero(woken))

    def wake_body(self, body):
        if self.island[body] != AWAKE:
            self.wake_islands(np.array([self.island[body]]))
        self.rest_time[body] = 0.0

    def wake_disturbed(self, world):
        """Wake the islands whose state was changed from outside since they fell asleep."""
        if self.island.max(initial=AWAKE) != AWAKE:
            self.wake_islands(disturbed_islands(self.island, world.pos, world.angle, world.vel,
                                                world.angvel, self.rest_pos, self.rest_angle))

    def wake_touched(self, arbiters):
        """Wake the islands awake bodies touch, until none is left (one round suffices unless
        two islands fell asleep touching, which union-find rules out; loop for safety)."""
        while True:
            labels = touched_islands(self.awake, self.island, arbiters.body1, arbiters.body2,
                                     arbiters.count)
            if not self.wake_islands(labels):
                return

    def after_step(self, world):
        """Rest times, islands, and the islands that fall asleep now."""
        root = label_islands(self.awake, world.arbiters.body1, world.arbiters.body2,
                             world.arbiters.count, world.joints.body1, world.joints.body2)
        was_awake = self.awake.copy()
        fell = settle(self.awake, self.rest_time, self.island, world.vel, world.angvel, root,
                      world.dt, self.linear_speed, self.angular_speed, self.sleep_time)
        if fell:
            now_asleep = was_awake & ~self.awake
            self.rest_pos[now_asleep] = world.pos[now_asleep]
            self.rest_angle[now_asleep] = world.angle[now_asleep]

    def arbiter_mask(self, arbiters):
        return self.awake[arbiters.body1] | self.awake[arbiters.body2]

    def joint_mask(self, joints):
        return self.awake[joints.body1] | self.awake[joints.body2]
