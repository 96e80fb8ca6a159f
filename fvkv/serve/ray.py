"""Past one GPU: ``fvkv serve`` replicas under Ray Serve, one per GPU, each a lane server of its own.

Each replica of the :func:`deploy`'d application builds the model (``model_factory()``, called inside the replica,
so the weights are made on its GPU) and runs an embedded :class:`fvkv.serve.server.Server` (its own lane runner)
on the replica's node; it registers the server's address with a small named registry actor. A session is
pinned to its replica for its whole life, since the memory lives there: the client's WebSocket goes straight to
that replica's server. :class:`LaneRouter` picks the replica for a new session: the one with a free lane and the
fewest busy lanes (by each replica's ``/health``), else the one with the shortest waiting queue.

Usage (``pip install -e ".[serve,ray]"``)::

    import ray
    from fvkv.serve.ray import deploy

    ray.init()
    router = deploy(my_model_factory, replicas=2, lanes=8, num_gpus=1)   # one replica per GPU
    with router.session() as session:                                    # a fvkv.serve.Session
        for result in session.stream(frames):
            ...
    router.shutdown()

``tests/test_serve_ray.py`` runs two replicas of a small model on the CPU with a local Ray instance; the
multi-GPU run (``num_gpus=1`` per replica) waits for a multi-GPU machine.
"""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Callable

from fvkv._validate import integer

#: The name of the registry actor the replicas report to (in Ray's ``fvkv`` namespace).
REGISTRY = "fvkv-serve-registry"


def _ray():
    try:
        import ray
        from ray import serve
    except ImportError as err:
        raise ImportError(f"fvkv.serve.ray needs Ray Serve: pip install 'fvkv[serve,ray]' ({err})") from None
    return ray, serve


def _registry_class():
    ray, _ = _ray()

    @ray.remote(num_cpus=0)
    class Registry:
        """Addresses of the live lane servers (one per replica)."""

        def __init__(self):
            self.urls: dict[str, str] = {}

        def register(self, replica: str, url: str) -> None:
            self.urls[replica] = url

        def unregister(self, replica: str) -> None:
            self.urls.pop(replica, None)

        def list(self) -> dict[str, str]:
            return dict(self.urls)

    return Registry


class LaneReplica:
    """One replica: the model, its lane server, its registration (the class Ray Serve deploys).

    Parameters
    ----------
    model_factory : callable
        ``() -> StreamVGGT``: called in the replica (picklable: a module-level function).
    lanes : int
    host : str
        The address the replica's server binds (a non-loopback host needs ``token``).
    token : str, optional
    server_options : dict
        Further :class:`fvkv.serve.ServeOptions` fields.
    build_options : dict
        Further :func:`fvkv.serve.build_server` arguments (``device``, ``cuda_graph``, cache options).
    """

    def __init__(self, model_factory: Callable, lanes: int, host: str, token, server_options: dict,
                 build_options: dict):  # fmt: skip
        ray, _ = _ray()
        from fvkv.serve.build import build_server
        from fvkv.serve.server import ServeOptions

        options = ServeOptions(host=host, port=0, token=token, **server_options)
        self.server = build_server(model_factory(), lanes=lanes, options=options, **build_options)
        self.url = self.server.start()
        context = ray.get_runtime_context()
        self.replica = context.get_actor_id() or self.url
        registry = ray.get_actor(REGISTRY, namespace="fvkv")
        ray.get(registry.register.remote(self.replica, self.url))

    def __call__(self, request=None) -> dict:
        """The replica's address and load (what ``/health`` says)."""
        return {"url": self.url, **self.server.sessions.snapshot()}

    def __del__(self):
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()


class LaneRouter:
    """Sends each new session to a replica with a free lane (the client then talks to that replica alone)."""

    def __init__(self, registry, token=None, timeout: float = 60.0):
        self.registry, self.token, self.timeout = registry, token, timeout

    def replicas(self) -> dict[str, str]:
        ray, _ = _ray()
        return ray.get(self.registry.list.remote())

    def loads(self) -> dict[str, dict]:
        """``{url: health}`` of every registered replica (a replica that does not answer is left out)."""
        out = {}
        for url in self.replicas().values():
            try:
                with urllib.request.urlopen("http" + url[2:] + "/health", timeout=self.timeout) as response:
                    out[url] = json.loads(response.read())
            except OSError:
                continue
        return out

    def pick(self) -> str:
        """The URL of the replica a new session should go to; ``RuntimeError`` when none answers."""
        loads = self.loads()
        if not loads:
            raise RuntimeError("no fvkv serve replica answers (deploy() first, or the replicas are down)")
        free = [(h["lanes_busy"], url) for url, h in loads.items() if h["lanes_busy"] < h["lanes"]]
        if free:
            return min(free)[1]
        return min((h["sessions_waiting"], url) for url, h in loads.items())[1]

    def session(self, **kwargs):
        """A :class:`fvkv.serve.Session` on the picked replica (pinned there for its life)."""
        from fvkv.serve.client import Client

        return Client(self.pick(), token=self.token, timeout=self.timeout).session(**kwargs)

    def shutdown(self) -> None:
        """Delete the application and the registry."""
        ray, serve = _ray()
        serve.delete("fvkv-serve")
        ray.kill(self.registry)


def deploy(model_factory: Callable, *, replicas: int, lanes: int, num_gpus: float = 0, host: str = "127.0.0.1",
           token: str | None = None, server_options: dict | None = None, build_options: dict | None = None,
           timeout: float = 60.0) -> LaneRouter:  # fmt: skip
    """Run ``replicas`` lane servers under Ray Serve (Ray initialised by the caller); returns their router.

    Parameters
    ----------
    model_factory : callable
        ``() -> StreamVGGT``, called once in each replica.
    replicas : int
        One per GPU on a GPU cluster.
    lanes : int
        Lanes (sessions) per replica.
    num_gpus : float
        GPUs each replica reserves (1 on a GPU cluster, 0 on the CPU).
    host, token
        Where each replica's server binds (its node's address for a cluster: a token is then required).
    server_options, build_options : dict
        :class:`fvkv.serve.ServeOptions` fields and :func:`fvkv.serve.build_server` arguments.
    """
    ray, serve = _ray()
    replicas = integer("replicas", replicas, minimum=1)
    try:
        registry = ray.get_actor(REGISTRY, namespace="fvkv")
    except ValueError:
        registry = _registry_class().options(name=REGISTRY, namespace="fvkv", lifetime="detached").remote()
    deployment = serve.deployment(
        LaneReplica,
        name="fvkv-lanes",
        num_replicas=replicas,
        ray_actor_options={"num_gpus": num_gpus, "num_cpus": 1},
    )
    app = deployment.bind(model_factory, lanes, host, token, server_options or {}, build_options or {})
    # No Ray HTTP proxy: clients talk to the replicas' own servers (a session's WebSocket stays on its replica).
    serve.start(proxy_location="Disabled")
    serve.run(app, name="fvkv-serve", route_prefix=None)
    router = LaneRouter(registry, token=token, timeout=timeout)
    import time

    deadline = time.monotonic() + timeout
    while len(router.replicas()) < replicas:
        if time.monotonic() > deadline:
            raise RuntimeError(f"only {len(router.replicas())} of {replicas} replicas registered in {timeout} s")
        time.sleep(0.1)
    return router
