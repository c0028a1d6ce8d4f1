"""The shards' supervisor in the ingress process: starts N shard actors spread over the Ray nodes,
keeps the map from world-id prefixes to shards, and every tick asks each shard how it is. A shard
that died (its process killed, its node gone) has its worlds made again on the live shard with
the fewest, from their kept snapshots, and its prefixes routed there; a new shard takes its
place. Every live shard is kept on the registry's active model (docs/DESIGN.md, shards).
"""
import logging
import threading
import time
from dataclasses import dataclass, field

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from service.shards.forward import ShardConnections
from service.shards.shard import Shard

log = logging.getLogger("hybrid_impulse.service")

TICK_S = 0.25  # how often every shard is asked how it is
INFO_TIMEOUT_S = 10.0  # a shard that has not answered one question in this long is presumed lost
# BLAS and torch threads for a shard's process: set before its NumPy loads (service/threads.py).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass(eq=False)
class ShardHandle:
    shard_id: str
    actor: object
    url: str
    pid: int
    node_id: str
    node_ip: str
    connections: ShardConnections
    prefixes: set = field(default_factory=set)  # the world-id prefixes it serves: its own, and adopted ones
    worlds: int = 0  # as it last said, plus what the ingress sent it or deleted since it was asked
    changes: int = 0  # worlds the ingress placed here less those it deleted, ever
    model_version: str | None = None
    asked: object = None  # the info() call in flight, since when, and `changes` then
    asked_at: float = 0.0
    changes_asked: int = 0

    def changed(self, count):
        """`count` worlds placed here (negative: deleted), known before the shard says so."""
        self.changes += count
        self.worlds += count

    def listing(self):
        return {"shard_id": self.shard_id, "url": self.url, "pid": self.pid, "node_id": self.node_id,
                "node_ip": self.node_ip, "worlds": self.worlds, "model_version": self.model_version,
                "prefixes": sorted(self.prefixes)}


class Supervisor:
    def __init__(self, settings, shards, host, models=None):
        """`shards` shard actors listening on `host`; `models` (service/shards/models.py) says which
        version every shard should serve."""
        self.settings = settings
        self.count = shards
        self.host = host
        self.models = models
        self.shards = {}  # shard id -> ShardHandle, live ones
        self.routes = {}  # world-id prefix (`s0-`) -> ShardHandle
        self.failovers = 0
        self.rehomed_worlds = 0
        self._next = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = None
        self._starting = 0

    # ------------------------------------------------------------------ shards

    def _new_shard(self, placement="SPREAD"):
        """Start one shard actor (placed by `placement`, a Ray scheduling strategy) and wait until
        it listens; its handle (not yet routed)."""
        with self._lock:
            shard_id = f"s{self._next}"
            self._next += 1
        threads = str(self.settings.torch_threads)
        actor = ray.remote(Shard).options(
            num_cpus=1, max_restarts=0, max_concurrency=8, scheduling_strategy=placement,
            runtime_env={"env_vars": {name: threads for name in THREAD_VARIABLES}},
        ).remote(self.settings.model_dump(mode="json"), shard_id, self.host)
        info = ray.get(actor.start.remote())
        host, port = info["url"].rsplit("//", 1)[1].rsplit(":", 1)
        return ShardHandle(shard_id, actor, info["url"], info["pid"], info["node_id"], info["node_ip"],
                           ShardConnections(host, int(port)), prefixes={f"{shard_id}-"}, worlds=info["worlds"],
                           model_version=info["model_version"])

    def _add(self, handle):
        with self._lock:
            self.shards[handle.shard_id] = handle
            for prefix in handle.prefixes:
                self.routes[prefix] = handle

    def start(self):
        """Start the shards (in parallel), then the watch thread."""
        handles, errors = [], []

        def one():
            try:
                handles.append(self._new_shard())
            except Exception as exc:  # reported below
                errors.append(exc)

        threads = [threading.Thread(target=one) for _ in range(self.count)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise RuntimeError(f"{len(errors)} of {self.count} shards did not start: {errors[0]}")
        for handle in sorted(handles, key=lambda h: int(h.shard_id[1:])):
            self._add(handle)
        self.sync_models()
        self._thread = threading.Thread(target=self._watch, name="shard-supervisor", daemon=True)
        self._thread.start()

    def stop(self):
        """Stop watching, let every shard's server finish what it answers, then end the actors."""
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10)
        handles = list(self.shards.values())
        refs = [h.actor.stop.remote() for h in handles]
        ray.wait(refs, num_returns=len(refs), timeout=12)
        for handle in handles:
            handle.connections.close()
            ray.kill(handle.actor)

    # ------------------------------------------------------------------ routing (read by the event loop)

    def shard_for(self, world_id):
        """The shard serving `world_id`, by its prefix (None: no shard names such worlds)."""
        prefix, dash, _ = world_id.partition("-")
        return self.routes.get(prefix + dash) if dash else None

    def live(self):
        return list(self.shards.values())

    def least_loaded(self, count=1):
        """The live shard with the fewest worlds, where `count` new ones go (None: none is live)."""
        shards = self.live()
        if not shards:
            return None
        chosen = min(shards, key=lambda h: (h.worlds, int(h.shard_id[1:])))
        chosen.changed(count)
        return chosen

    def suspect(self, handle):
        """The ingress could not reach `handle`: look at it now rather than at the next tick."""
        self._wake.set()

    # ------------------------------------------------------------------ watching

    def _watch(self):
        while not self._stopping.is_set():
            self._wake.wait(TICK_S)
            self._wake.clear()
            if self._stopping.is_set():
                return
            try:
                self.tick()
            except Exception:  # the watch goes on; the next tick tries again
                log.exception("shard supervisor tick failed")

    def tick(self):
        """Ask every live shard how it is (one call in flight each); fail over the dead ones."""
        now = time.monotonic()
        for handle in self.live():
            if handle.asked is None:
                handle.asked, handle.asked_at, handle.changes_asked = handle.actor.info.remote(), now, handle.changes
        asked = {h.asked: h for h in self.live()}
        ready = ray.wait(list(asked), num_returns=len(asked), timeout=0.2)[0] if asked else []
        for ref in ready:
            handle = asked[ref]
            handle.asked = None
            try:
                info = ray.get(ref)
            except RayActorError as exc:
                self.fail_over(handle, f"its actor died ({type(exc).__name__})")
                continue
            except RayError as exc:
                log.warning("shard %s did not say how it is: %s", handle.shard_id, exc)
                continue
            # Worlds placed or deleted since the question may not be in the answer yet.
            handle.worlds = info["worlds"] + handle.changes - handle.changes_asked
            handle.model_version = info["model_version"]
        for handle in self.live():
            if handle.asked is not None and now - handle.asked_at > INFO_TIMEOUT_S:
                self.fail_over(handle, f"no answer in {INFO_TIMEOUT_S:g} s")
        self.sync_models(quiet=True)

    def fail_over(self, dead, why):
        """Move a dead shard's worlds to the live shard with the fewest, and start one in its place."""
        with self._lock:
            if self.shards.pop(dead.shard_id, None) is None:
                return  # already done
        log.warning("shard %s (pid %d on %s) is lost: %s; moving its worlds", dead.shard_id, dead.pid, dead.node_ip,
                    why)
        try:
            ray.kill(dead.actor)  # if it is only unreachable, it must not go on writing its worlds
        except RayError:
            pass
        dead.connections.close()
        while not self._stopping.is_set():
            adopter = min(self.live(), key=lambda h: h.worlds, default=None)
            if adopter is None:
                adopter = self._replace()
                if adopter is None:
                    time.sleep(1.0)
                    continue
            try:
                moved = ray.get(adopter.actor.adopt.remote(sorted(dead.prefixes)), timeout=120)
            except RayActorError:
                self.fail_over(adopter, "it died while taking in another shard's worlds")
                continue
            except (GetTimeoutError, RayError) as exc:
                log.error("shard %s could not take in %s's worlds: %s", adopter.shard_id, dead.shard_id, exc)
                time.sleep(0.5)
                continue
            with self._lock:
                adopter.prefixes |= dead.prefixes
                adopter.worlds += moved
                for prefix in dead.prefixes:
                    self.routes[prefix] = adopter
                self.failovers += 1
                self.rehomed_worlds += moved
            log.warning("shard %s took in %d worlds of shard %s", adopter.shard_id, moved, dead.shard_id)
            break
        threading.Thread(target=self._replace, name="shard-replacement", daemon=True).start()

    def _replace(self):
        """A new shard to bring the count back to N (its own prefix, no worlds yet); None if it fails."""
        with self._lock:
            if len(self.shards) + self._starting >= self.count or self._stopping.is_set():
                return None
            self._starting += 1
        try:
            handle = self._new_shard(self._emptiest_node())
        except Exception as exc:
            log.error("a replacement shard did not start: %s", exc)
            return None
        finally:
            with self._lock:
                self._starting -= 1
        self._add(handle)
        self.sync_models(quiet=True)
        return handle

    def _emptiest_node(self):
        """Where a replacement goes: the live node with a CPU that holds the fewest live shards
        (soft: anywhere else if it is full), so worlds stay spread over the nodes; SPREAD if none."""
        held = {}
        for handle in self.live():
            held[handle.node_id] = held.get(handle.node_id, 0) + 1
        nodes = [n["NodeID"] for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) >= 1]
        if not nodes:
            return "SPREAD"
        return NodeAffinitySchedulingStrategy(min(nodes, key=lambda node: held.get(node, 0)), soft=True)

    # ------------------------------------------------------------------ models

    def sync_models(self, quiet=False, timeout=30.0):
        """Push the active model to every live shard not serving it yet; with `quiet`, without
        waiting (the next tick sees their versions), else until they all answer."""
        if self.models is None:
            return True
        version = self.models.active_version()
        if version is None:
            return True
        behind = [h for h in self.live() if h.model_version != version]
        if not behind:
            return True
        files = self.models.files_of(version)
        refs = {h.actor.use_model.remote(version, files): h for h in behind}
        if quiet:
            for handle in behind:
                handle.model_version = version  # pushed; a failure shows at its next info()
            return True
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=timeout)
        ok = len(ready) == len(refs)
        for ref in ready:
            try:
                refs[ref].model_version = ray.get(ref)
            except RayError as exc:
                log.warning("shard %s did not take model %s: %s", refs[ref].shard_id, version, exc)
                ok = False
        return ok
