"""A small Python client for the worlds routes: create (from a scene or a snapshot, k copies), step
with actions, snapshot, batch steps, reset, delete.

    from client import Client
    with Client("http://127.0.0.1:8000") as api:
        world = api.create(scene="bomb_box", solver="analytic")
        api.step(world["world_id"], 30, actions=[{"body": 2, "impulse": [0, 400], "point": [0, 15.5]}])
        snap = api.snapshot(world["world_id"])
        branches = api.create(snapshot=snap, copies=4)["world_ids"]
        results = api.batch([{"world_id": w, "steps": 10} for w in branches])

Requests and answers go as msgpack (packed=True, the default), so each state is one NumPy array, (bodies, 6):
x, y, angle, vx, vy, angular velocity (`bodies` of a result). An error answer raises
RequestFailed with the server's status, code and field.

Against `serve --shards N` the client learns the map (GET /v1/shards: each shard's address and
the world-id prefixes it serves) and sends a world's own requests (get, step, snapshot, reset,
delete) straight to its shard, so the ingress's hop is off their path (docs/DESIGN.md, shards).
Creating worlds, batches and listings go through the ingress, which spreads and splits them. A
shard the client cannot reach (gone, or an address it cannot route to, tried for
SHARD_CONNECT_S) or that no longer has the world sends the request back to the ingress, which
waits for a failed shard's worlds to come back; the map is learned again on the next request.
A shard cut off after the request went out is RequestFailed 503 `shard_failed`, as the ingress
answers it. `direct=False` always goes through the server.
"""
import base64

import httpx
import msgpack
import numpy as np

MSGPACK = "application/msgpack"
# How long the client tries to reach a shard before it goes through the ingress instead.
SHARD_CONNECT_S = 2.0


class RequestFailed(Exception):
    """The server answered an error: `status`, `code` (e.g. invalid_action), `field` (e.g. actions[0].body)."""

    def __init__(self, status, body):
        self.status = status
        self.body = body if isinstance(body, dict) else {}
        self.code = self.body.get("error")
        self.field = self.body.get("field")
        super().__init__(f"{status} {self.code}: {self.body.get('detail', body)}")


def bodies(answer):
    """A world's state from an answer (packed or JSON) as a (bodies, 6) float64 array (a new one)."""
    state = answer["state"]
    if "data" in state:
        return np.frombuffer(state["data"], dtype=state["dtype"]).reshape(state["shape"]).copy()
    columns = [np.asarray(state["position"], dtype=float), np.asarray(state["rotation"], dtype=float)[:, None],
               np.asarray(state["velocity"], dtype=float), np.asarray(state["angular_velocity"], dtype=float)[:, None]]
    return np.hstack(columns)


def json_document(snapshot):
    """A snapshot document with its arrays' bytes as base64 text, as POST /v1/worlds takes it
    (a binary snapshot converted; a JSON one returned as it is)."""
    out = {}
    for key, value in snapshot.items():
        if isinstance(value, dict) and isinstance(value.get("data"), (bytes, bytearray)):
            value = {**value, "data": base64.b64encode(value["data"]).decode("ascii")}
        elif isinstance(value, dict) and key not in ("world",):
            value = json_document(value)
        out[key] = value
    return out


class Client:
    """The worlds routes over one keep-alive connection (`http`: an httpx.Client to use instead,
    e.g. a test's). Every method returns the answer's body."""

    def __init__(self, base_url="http://127.0.0.1:8000", *, packed=True, timeout=60.0, http=None, direct=True):
        self.packed = packed
        self.timeout = timeout
        self.direct = direct
        self._own = http is None
        self.http = http if http is not None else httpx.Client(base_url=base_url, timeout=timeout)
        self._map = None  # world-id prefix -> shard URL, from GET /v1/shards ({}: not sharded)
        self._shards = {}  # shard URL -> its httpx.Client
        self._unreachable = set()  # shard URLs this client could not connect to

    def close(self):
        for shard in self._shards.values():
            shard.close()
        self._shards.clear()
        if self._own:
            self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- routes

    def create(self, scene=None, *, params=None, spec=None, snapshot=None, solver=None, model_k=None, copies=None):
        """A new world (or `copies` of one: the answer's `world_ids`) from a scene name, a spec or a snapshot."""
        body = {"scene": scene, "params": params, "spec": spec, "solver": solver, "model_k": model_k,
                "copies": copies, "snapshot": snapshot if snapshot is None or self.packed else json_document(snapshot)}
        return self._call("POST", "/v1/worlds", {k: v for k, v in body.items() if v is not None})

    def get(self, world_id):
        return self._call("GET", f"/v1/worlds/{world_id}", world_id=world_id)

    def step(self, world_id, steps=1, actions=None, expected_step=None):
        """`expected_step`: the world's step as the last answer gave it; a world elsewhere is not
        stepped (RequestFailed 409 step_mismatch), so a retried request never steps twice."""
        body = {"steps": steps}
        if actions:
            body["actions"] = list(actions)
        if expected_step is not None:
            body["expected_step"] = expected_step
        return self._call("POST", f"/v1/worlds/{world_id}/step", body, world_id=world_id)

    def batch(self, items):
        """Step many worlds in one request: items [{"world_id", "steps", "actions"}]; the results, in order."""
        return self._call("POST", "/v1/batch/step", {"items": list(items)})["results"]

    def snapshot(self, world_id, binary=None):
        """The world's snapshot document (binary: its arrays as bytes; default: as the client is packed)."""
        return self._call("GET", f"/v1/worlds/{world_id}/snapshot", packed=self.packed if binary is None else binary,
                          world_id=world_id)

    def reset(self, world_id):
        return self._call("POST", f"/v1/worlds/{world_id}/reset", {}, world_id=world_id)

    def delete(self, world_id):
        response = self._send(world_id, "DELETE", f"/v1/worlds/{world_id}")
        if response.status_code not in (204, 404):
            raise RequestFailed(response.status_code, _error_body(response))

    # ---------------------------------------------------------------- the shards' map

    def _send(self, world_id, method, url, **kwargs):
        """The request on the world's shard's own connection, if the map names one this client
        can reach and that shard has the world; else on the server's."""
        shard_url = self._shard_url(world_id) if world_id is not None and self.direct else None
        if shard_url is not None:
            shard = self._shards.get(shard_url)
            if shard is None:
                shard = self._shards[shard_url] = httpx.Client(
                    base_url=shard_url, timeout=httpx.Timeout(self.timeout, connect=SHARD_CONNECT_S))
            try:
                response = shard.request(method, url, **kwargs)
            except (httpx.ConnectError, httpx.ConnectTimeout):  # nothing was sent: the ingress may
                self._unreachable.add(shard_url)
                self._map = None
            except (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError) as exc:  # cut off once sent
                self._map = None
                raise RequestFailed(503, {"error": "shard_failed", "detail": (
                    f"the shard serving world {world_id!r} stopped while it handled this request ({exc}); it may "
                    "or may not have happened: GET the world (or step with expected_step) to know")}) from None
            else:
                if response.status_code != 404:
                    return response
                self._map = None  # moved (a failover) or gone: the ingress knows which
        return self.http.request(method, url, **kwargs)

    def _shard_url(self, world_id):
        """The world's shard's URL from the map (learned now if need be), unless it is unreachable."""
        if self._map is None:
            self._map = self._learn_map()
        url = self._map.get(world_id.split("-", 1)[0] + "-")
        return None if url in self._unreachable else url

    def _learn_map(self):
        """{world-id prefix: shard URL} from GET /v1/shards ({} from a single process, which has none)."""
        response = self.http.get("/v1/shards", headers={"accept": "application/json"})
        if response.status_code != 200:
            return {}
        return {prefix: shard["url"] for shard in response.json().get("shards", []) if shard.get("url")
                for prefix in shard.get("prefixes", ())}

    def _call(self, method, url, body=None, packed=None, world_id=None):
        packed = self.packed if packed is None else packed
        headers = {"accept": MSGPACK if packed else "application/json"}
        if body is None:
            response = self._send(world_id, method, url, headers=headers)
        elif packed:  # the body in msgpack too: a binary snapshot's arrays travel as bytes, not base64
            response = self._send(world_id, method, url, content=msgpack.packb(body, use_bin_type=True),
                                  headers={**headers, "content-type": MSGPACK})
        else:
            response = self._send(world_id, method, url, json=body, headers=headers)
        if response.status_code >= 400:
            raise RequestFailed(response.status_code, _error_body(response))
        if response.headers.get("content-type", "").startswith(MSGPACK):
            return msgpack.unpackb(response.content, raw=False)
        return response.json()


def _error_body(response):
    try:
        return response.json()
    except ValueError:
        return {"detail": response.text[:200]}
