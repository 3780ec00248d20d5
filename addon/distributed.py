"""The bake on a Dask cluster: one task per pending chunk, written into the shared chunk cache.

``bake(..., render_chunks=on_cluster(cluster))`` (and ``./pvrt bake FILE.blend --cluster
ADDRESS``) prepares the bake
as usual (parts, chunk layout, cache index) and then, instead of rendering the pending chunks
itself, submits each one as a task to Dask's distributed scheduler:

``"tcp://host:port"``
    a running ``dask scheduler`` with ``dask worker tcp://host:port`` processes on a farm;
``"local:N"``
    a ``LocalCluster`` of N single-threaded worker processes on this machine;
a ``distributed.Client``
    an existing connection (tests, benchmarks); it is left open.

Every Dask worker process keeps one Blender session: a child process that runs the bpy module
in this Python (or ``$PVRT_BLENDER -b``, a Blender binary, when that is what the machine has),
driven through a pipe. bpy must stay in the thread that imported it, which a Dask task thread
is not; and a Blender crash then fails one task instead of the worker. On its first chunk the
session opens the saved .blend, checks that the volume, transfer function, mesh and renderer
settings hash to the client's (the cache index's ``inputs``), reads the chunk layout from the
cache folder, and keeps its render scene for the next chunks. It calls
:func:`.bake.render_chunk`, the function the single-process loop calls, which writes the chunk
through the cache's atomic write; the per-chunk Cycles seed comes from the bake seed and the
chunk index, so the result is the same as the single-process bake's, chunk for chunk.

The cache folder must be reachable at the same path from every worker (a shared folder). At
start every worker reads a probe file the client wrote there and writes one back; a worker
that cannot stops the bake with a one-line error. Workers that mount the share elsewhere set
``PVRT_PATH_MAP="CLIENT_PREFIX=WORKER_PREFIX[;...]"``. ``PVRT_CYCLES_THREADS=K`` limits each
worker's Cycles renders to K threads (several workers on one machine; the numbers do not
depend on it).

Faults: a worker that dies mid-task (SIGKILL, out of memory) has its task re-run elsewhere by
the scheduler (``allowed-failures``: local clusters get :data:`ALLOWED_FAILURES`; on a farm it
is the scheduler's setting, ``DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES``); a task that
raises is submitted once more, and a chunk that fails twice for the same reason stops the bake
with that reason. A killed client leaves the finished chunks in the cache: ``--resume``
submits only the missing ones.

Dask is imported only here and only when a cluster is used: the extension works without it.
"""

from __future__ import annotations

import os
import sys
import time
import types
import uuid
from contextlib import contextmanager
from pathlib import Path


#: ``distributed.scheduler.allowed-failures`` of local clusters: a chunk whose worker died
#: (SIGKILL, out of memory) is re-run; one that kills ``ALLOWED_FAILURES + 1`` workers stops
#: the bake (a chunk that crashes Blender every time).
ALLOWED_FAILURES = 2
#: Attempts of a chunk whose task raises; the bake stops earlier when a reason repeats.
MAX_ATTEMPTS = 3
#: Seconds to wait for the first worker of a remote scheduler.
WORKER_TIMEOUT = 120.0


class ClusterError(RuntimeError):
    """The cluster cannot run the bake; ``str()`` is one line."""


def _bake_error(message):
    from .bake import BakeError

    return BakeError(message)


def _dask():
    try:
        import distributed
    except ImportError:
        raise _bake_error("baking on a cluster needs the Python packages dask and distributed "
                          "(pip install dask distributed)") from None
    return distributed


# ----------------------------------------------------------------------------- paths


def map_path(path, mapping: str | None = None) -> str:
    """``path`` as this machine sees it, after ``PVRT_PATH_MAP`` ("CLIENT=WORKER;...")."""
    path = str(path)
    mapping = os.environ.get("PVRT_PATH_MAP", "") if mapping is None else mapping
    for item in filter(None, (m.strip() for m in mapping.split(";"))):
        src, _, dst = item.partition("=")
        if src and (path == src or path.startswith(src.rstrip("/") + "/")):
            return dst.rstrip("/") + path[len(src.rstrip("/")):]
    return path


# ----------------------------------------------------------------------------- Dask side


def _detached(fn):
    """A copy of ``fn`` that cloudpickle sends by value, with no module globals: it runs in a
    Dask worker process that need not have the extension (or bpy) importable at all."""
    g = {"__builtins__": __builtins__}
    copy = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__)
    copy.__module__ = "__pvrt_dask_task__"
    copy.__qualname__ = fn.__name__
    return copy


def _entry(what, job, *args):
    """The task, in the Dask worker process (sent by value, standard library only).

    ``"probe"``: the shared-folder check (read the client's probe file, write one back).
    ``"run_chunk"``: hand the chunk to this worker process's Blender session, a child process
    (the ``bpy`` module in this Python, or ``$PVRT_BLENDER -b``) that runs
    :func:`serve` in its main thread: bpy must stay in the thread that imported it, and a
    Blender crash then fails the task instead of killing the worker. Errors come back as
    ``RuntimeError(reason, where)`` (builtins only, so the client can unpickle them).
    """
    import os
    import pickle
    import socket
    import struct
    import subprocess
    import sys
    import threading
    import types

    where = f"{socket.gethostname()} pid {os.getpid()}"

    def mapped(path):
        for item in filter(None, (m.strip() for m in os.environ.get("PVRT_PATH_MAP", "").split(";"))):
            src, _, dst = item.partition("=")
            src = src.rstrip("/")
            if src and (path == src or path.startswith(src + "/")):
                return dst.rstrip("/") + path[len(src):]
        return path

    if what == "probe":
        token = args[0]
        cache_dir = mapped(job["cache"])
        theirs = os.path.join(cache_dir, f".probe-{token}-client")
        try:
            with open(theirs) as f:
                seen = f.read()
        except OSError as exc:
            raise RuntimeError(f"this worker cannot read {theirs} ({exc.strerror or exc}): "
                               "the cache folder is not shared", where) from None
        if seen != token:
            raise RuntimeError(f"{theirs} holds something else on this worker: the cache "
                               "folder is not shared", where)
        mine = f".probe-{token}-{socket.gethostname()}-{os.getpid()}"
        try:
            with open(os.path.join(cache_dir, mine), "w") as f:
                f.write(token)
        except OSError as exc:
            raise RuntimeError(f"this worker cannot write into {cache_dir} "
                               f"({exc.strerror or exc})", where) from None
        return {"host": socket.gethostname(), "pid": os.getpid(), "probe": mine}

    state = sys.modules.get("__pvrt_worker__")
    if state is None:
        state = sys.modules["__pvrt_worker__"] = types.ModuleType("__pvrt_worker__")
        state.lock, state.child = threading.Lock(), None

    def read_exactly(fd, n):
        out = b""
        while len(out) < n:
            block = os.read(fd, n - len(out))
            if not block:
                return None
            out += block
        return out

    def receive(child):
        head = read_exactly(child.reply, 8)
        body = read_exactly(child.reply, struct.unpack("<Q", head)[0]) if head else None
        if body is None:
            code = child.proc.wait()
            how = f"signal {-code}" if code < 0 else f"code {code}"
            raise RuntimeError(f"the Blender process exited ({how}) while rendering", where)
        return pickle.loads(body)

    BOOT = r'''
import importlib, importlib.util, os, pickle, struct, sys
fi, fo = (int(x) for x in os.environ["PVRT_FDS"].split(","))
def load():
    root = os.environ["PVRT_ROOT"]
    init = os.path.join(root, "__init__.py")
    if os.path.isfile(init):
        spec = importlib.util.spec_from_file_location("pvrt", init,
                                                      submodule_search_locations=[root])
        mod = importlib.util.module_from_spec(spec)
        sys.modules["pvrt"] = mod
        spec.loader.exec_module(mod)
        return mod
    for name in ("pvrt", os.environ.get("PVRT_PACKAGE", "pvrt")):
        try:
            return importlib.import_module(name)
        except Exception:
            pass
    raise RuntimeError(f"the PVRT extension is neither at {root} nor importable as pvrt "
                       "here: see the README's 'Baking on a cluster'")
try:
    serve = importlib.import_module(load().__name__ + ".addon.distributed").serve
except Exception as exc:
    data = pickle.dumps({"error": " ".join(str(exc).split()) or type(exc).__name__})
    os.write(fo, struct.pack("<Q", len(data)) + data)
    sys.exit(3)
serve(fi, fo)
'''

    with state.lock:                 # one Blender session per worker process, one chunk at a time
        child = state.child
        if child is None or child.proc.poll() is not None:
            req_r, req_w = os.pipe()
            rep_r, rep_w = os.pipe()
            env = dict(os.environ, PVRT_ROOT=mapped(job["root"]), PVRT_PACKAGE=job["package"],
                       PVRT_FDS=f"{req_r},{rep_w}")
            blender = os.environ.get("PVRT_BLENDER")
            cmd = ([blender, "-b", "--factory-startup", "--python-expr", BOOT] if blender
                   else [os.environ.get("PVRT_PYTHON", sys.executable), "-c", BOOT])
            try:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=2, stderr=2,
                                        pass_fds=(req_r, rep_w), env=env)
            except OSError as exc:
                raise RuntimeError(f"cannot start Blender ({cmd[0]}): {exc}", where) from None
            finally:
                os.close(req_r)
                os.close(rep_w)
            child = state.child = types.SimpleNamespace(proc=proc, request=req_w, reply=rep_r)
        data = pickle.dumps((job, args), protocol=4)
        try:
            os.write(child.request, struct.pack("<Q", len(data)) + data)
        except OSError:
            pass                     # it died: receive() says how
        answer = receive(child)
    if "error" in answer:
        raise RuntimeError(answer["error"], where)
    result = answer["ok"]
    try:
        from distributed import get_worker

        result["worker"] = get_worker().address
    except (ImportError, ValueError):
        result["worker"] = where
    result["host"] = socket.gethostname()
    return result


_ENTRY = _detached(_entry)


# ----------------------------------------------------------------------------- Blender side


def serve(fd_in: int, fd_out: int):
    """The Blender process of one Dask worker: render the chunks it is sent until EOF.

    Requests and answers are length-prefixed pickles on two pipes (stdout is Blender's log).
    """
    import pickle
    import struct

    def read_exactly(n):
        out = b""
        while len(out) < n:
            block = os.read(fd_in, n - len(out))
            if not block:
                return None
            out += block
        return out

    while True:
        head = read_exactly(8)
        body = read_exactly(struct.unpack("<Q", head)[0]) if head else None
        if body is None:
            return
        job, (part, i) = pickle.loads(body)
        try:
            answer = {"ok": render_here(job, part, i)}
        except Exception as exc:  # noqa: BLE001 - one line back to the client
            answer = {"error": " ".join(str(exc).split()) or type(exc).__name__}
        data = pickle.dumps(answer, protocol=4)
        try:
            os.write(fd_out, struct.pack("<Q", len(data)) + data)
        except OSError:
            return                   # the worker is gone


_state: dict = {}          # this Blender process's open bake


class _WorkerBake:
    """What a worker needs to render chunks of one bake (built once per worker and bake)."""

    def __init__(self, job):
        import json

        import bpy

        from . import bake, bake_cache
        from .bake_cache import BakeCache, Part
        from .scene import find_object, surface_arrays

        cache_dir = Path(map_path(job["cache"]))
        try:
            index = json.loads((cache_dir / bake_cache.INDEX).read_text())
        except (OSError, ValueError) as exc:
            why = getattr(exc, "strerror", None) or exc
            raise ClusterError(
                f"the bake cache {cache_dir} is not reachable from this worker ({why}); the "
                "cache folder must be shared by all workers") from None
        if index.get("inputs") != job["inputs"]:
            raise ClusterError(f"the bake cache {cache_dir} holds another bake than the "
                               "client's (was it restarted?)")
        blend = map_path(job["blend"])
        if not os.path.isfile(blend):
            raise ClusterError(f"the .blend {blend} is not reachable from this worker; it "
                               "must be on a folder shared by all workers")
        # a new bake (new token): open the file again, it may have changed on disk
        bake.release_renderer()
        bpy.ops.wm.open_mainfile(filepath=blend)
        surface, volume = find_object("surface"), find_object("volume")
        if surface is None or volume is None:
            raise ClusterError(f"{blend} has no PVRT Surface and PVRT Volume")
        settings = job["settings"]
        inputs = {k: str(v) for k, v in bake.input_hashes(surface, volume, job["method"],
                                                          settings).items()}
        diffs = [k for k in sorted(set(inputs) | set(job["inputs"]))
                 if inputs.get(k) != job["inputs"].get(k)]
        if not bake_cache.placed_alike(job.get("placement"), bake.surface_offset(surface, volume),
                                       float(job.get("placement_tolerance", 0.0))):
            diffs.append("placement")
        if diffs:
            raise ClusterError(f"the saved {blend} differs from the client's scene "
                               f"({', '.join(diffs)} differ): save the .blend before baking "
                               "on a cluster")
        parts = []
        for name, spec in index["parts"].items():
            try:
                parts.append(Part.from_spec(cache_dir, name, spec))
            except (OSError, ValueError, KeyError):
                raise ClusterError(f"the layout of part {name} in {cache_dir} does not match "
                                   "its index") from None
        self.parts = {p.name: p for p in parts}
        self.cache = BakeCache(cache_dir, inputs, parts)
        self.pos, _ = surface_arrays(surface)
        self.eps = bake.EPS_VOXELS * bake.voxel_size(volume)
        self.method = job["method"]
        self.ortho = None
        if self.method == "ortho":
            self.ortho = bake._OrthoSetup(surface, self.pos, bake.voxel_size(volume),
                                          job["ortho_pixel_voxels"])
        self.volume = volume
        self.job = job
        self.key = bake.renderer_key(volume, inputs, self.method, bool(settings["persistent"]))

    def renderer(self):
        from . import bake

        s = self.job["settings"]
        renderer = bake._renderer_for(self.key, self.volume, self.method, s["device"],
                                      bool(s["biased"]), float(s["step_rate"]),
                                      bool(s["persistent"]))
        threads = int(os.environ.get("PVRT_CYCLES_THREADS", "0") or 0)
        if threads > 0:     # several workers on one machine: share its cores between them
            renderer.scene.render.threads_mode = "FIXED"
            renderer.scene.render.threads = threads
        return renderer


def render_here(job, part: str, i: int) -> dict:
    """Render chunk ``i`` of ``part`` of the client's bake into the shared cache (Blender side)."""
    from . import bake

    t0 = time.perf_counter()
    ident = (job["token"], job["blend"])
    if _state.get("ident") != ident:
        _state.clear()
        _state.update(bake=_WorkerBake(job), ident=ident)
    ctx = _state["bake"]
    t1 = time.perf_counter()
    n = bake.render_chunk(ctx.renderer(), ctx.cache, ctx.parts[part], int(i), ctx.pos,
                          ctx.eps, ctx.ortho)
    return {"part": part, "chunk": int(i), "rays": int(n), "seconds": time.perf_counter() - t1,
            "setup_s": t1 - t0, "pid": os.getpid()}


# ----------------------------------------------------------------------------- client side


def parse_cluster(spec) -> tuple[str, object]:
    """("client", Client) | ("local", N) | ("address", "tcp://...") from ``--cluster``."""
    if not isinstance(spec, str):
        return "client", spec
    text = spec.strip()
    if text.startswith("local"):
        _, _, n = text.partition(":")
        try:
            count = int(n) if n else (os.cpu_count() or 1)
        except ValueError:
            count = 0
        if count < 1:
            raise _bake_error(f"--cluster {spec!r}: write local:N with N >= 1 worker processes")
        return "local", count
    if "://" not in text:
        text = "tcp://" + text
    return "address", text


def _is_blender_scripts(path: str) -> bool:
    parts = path.replace("\\", "/").split("/")
    return "scripts" in parts and "bpy" in parts[:parts.index("scripts")]


def _spawnable_sys_path():
    """Move Blender's ``<site>/bpy/<version>/scripts/...`` folders to the end of sys.path.

    Local workers are spawned with this process's sys.path; importing bpy put those folders
    first, and their ``bpy/`` would shadow the real module in the new process (``No module
    named '_bpy'``). Here bpy is imported already, and nothing else in them clashes.
    """
    blender = [p for p in sys.path if _is_blender_scripts(p)]
    if blender:
        sys.path[:] = [p for p in sys.path if not _is_blender_scripts(p)] + blender


@contextmanager
def connect(cluster, log=print):
    """A ``distributed.Client`` for ``cluster`` (see :func:`parse_cluster`), closed after."""
    kind, value = parse_cluster(cluster)
    if kind == "client":
        yield value
        return
    distributed = _dask()
    import dask

    if kind == "local":
        import logging

        _spawnable_sys_path()
        import bpy

        if bpy.app.binary_path and not os.environ.get("PVRT_BLENDER"):
            # a client inside a Blender binary (the sidebar's worker): its Python has no bpy
            # module, so the workers' Blender sessions run this Blender in background mode
            os.environ["PVRT_BLENDER"] = bpy.app.binary_path
        with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                              "distributed.scheduler.worker-saturation": 1.0}):
            local = distributed.LocalCluster(
                n_workers=value, threads_per_worker=1, processes=True,
                dashboard_address=":0", memory_limit=0, silence_logs=logging.ERROR)
            client = distributed.Client(local)
        try:
            yield client
        finally:
            client.close()
            local.close()
        return
    try:
        client = distributed.Client(value, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise _bake_error(f"cannot reach the Dask scheduler at {value}: "
                          f"{' '.join(str(exc).split())}") from None
    try:
        yield client
    finally:
        client.close()


def _dashboard(client) -> str | None:
    try:
        if "dashboard" in client.scheduler_info().get("services", {}):
            return client.dashboard_link
    except Exception:  # noqa: BLE001 - informational only
        pass
    return None


def _reason(exc) -> tuple[str, str]:
    """(one-line reason, where) of a task's exception."""
    args = getattr(exc, "args", ())
    if isinstance(exc, RuntimeError) and len(args) == 2 and all(isinstance(a, str) for a in args):
        return args[0], args[1]
    return " ".join(str(exc).split()) or type(exc).__name__, "?"


def check_shared(client, job) -> list[dict]:
    """Every worker reads a probe file the client wrote into the cache folder and writes one
    back, which the client reads: raises BakeError naming the worker that cannot."""
    cache_dir = Path(job["cache"])
    token = uuid.uuid4().hex
    mine = cache_dir / f".probe-{token}-client"
    mine.write_text(token)
    try:
        try:
            answers = client.run(_ENTRY, "probe", job, token, on_error="return")
        except Exception as exc:  # noqa: BLE001
            raise _bake_error(f"the cluster's workers did not answer: {_reason(exc)[0]}") from None
        seen = []
        for worker, answer in sorted(answers.items()):
            if isinstance(answer, BaseException):
                reason, where = _reason(answer)
                raise _bake_error(f"worker {worker} ({where}): {reason}")
            back = cache_dir / answer["probe"]
            try:
                ok = back.read_text() == token
            except OSError:
                ok = False
            if not ok:
                raise _bake_error(f"worker {worker} ({answer['host']}) wrote its probe into "
                                  f"its own {cache_dir}, not the client's: the cache folder "
                                  "must be shared by all workers")
            seen.append({"worker": worker, **answer})
        return seen
    finally:
        for f in cache_dir.glob(f".probe-{token}-*"):
            try:
                f.unlink()
            except OSError:
                pass


def on_cluster(cluster):
    """The ``render_chunks`` of :func:`.bake.bake` for ``cluster``: ``"tcp://host:port"`` (a
    running ``dask scheduler``), ``"local:N"`` (N local worker processes) or a
    ``distributed.Client``. Workers open the saved .blend (``bpy.data.filepath``) and write
    into the bake's cache folder, which must be a folder they all reach."""
    def render_chunks(pending, cache, **kwargs):
        return render_on_cluster(cluster, pending, cache, **kwargs)
    return render_chunks


def render_on_cluster(cluster, pending, cache, *, inputs, settings, ortho_pixel_voxels=0.5,
                      check_cancel=None, log=print, stats=None):
    """Render ``pending`` [(Part, chunk index)] of the opened ``cache`` on ``cluster``.

    A generator, like the local loop of :func:`.bake.bake`: yields ``(part, i, rays,
    seconds, worker)`` as chunks finish (in any order). ``stats`` (a dict) receives the
    cluster's address, dashboard and per-worker throughput.
    """
    import bpy

    from .bake import BakeError

    if not bpy.data.filepath:
        raise BakeError("save the .blend first: the cluster's workers open the saved file")
    stats = {} if stats is None else stats
    if not pending:
        return
    root = Path(__file__).resolve().parent.parent
    package = __name__.rsplit(".", 2)[0]
    job = {"blend": str(Path(bpy.path.abspath(bpy.data.filepath)).resolve()),
           "cache": str(Path(cache.path).resolve()), "inputs": dict(cache.inputs),
           "placement": None if cache.placement is None else cache.placement.tolist(),
           "placement_tolerance": cache.placement_tolerance,
           "method": cache.inputs["method"], "settings": dict(settings),
           "ortho_pixel_voxels": float(ortho_pixel_voxels), "root": str(root),
           "package": package, "token": uuid.uuid4().hex}
    workers = {}
    with connect(cluster, log) as client:
        distributed = _dask()
        from distributed.scheduler import KilledWorker

        address = client.scheduler.address
        if not client.scheduler_info().get("workers"):
            log(f"waiting for workers at {address}")
            try:
                client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
            except (TimeoutError, OSError):
                raise BakeError(f"no Dask workers joined the scheduler at {address} in "
                                f"{WORKER_TIMEOUT:.0f} s") from None
        board = _dashboard(client)
        n_workers = len(client.scheduler_info()["workers"])
        stats.update(cluster=address, dashboard=board, workers={})
        log(f"Dask cluster {address}: {n_workers} worker(s)"
            + (f", dashboard {board}" if board else ""))
        check_shared(client, job)
        futures = {}
        attempts = {}

        def submit(part, i):
            n = attempts.setdefault((part.name, i), 0)
            key = f"pvrt-chunk-{job['token'][:12]}-{part.name}-{i:05d}-{n}"
            fut = client.submit(_ENTRY, "run_chunk", job, part.name, i, key=key, pure=False)
            futures[fut] = (part, i)
            return fut

        failures: dict = {}
        ac = distributed.as_completed([submit(p, i) for p, i in pending])
        try:
            for fut in ac:
                part, i = futures.pop(fut)
                if fut.status != "finished":
                    if fut.status == "cancelled":
                        reason, where = "the scheduler cancelled the task", "?"
                    else:
                        exc = fut.exception()
                        if isinstance(exc, KilledWorker):
                            raise BakeError(
                                f"chunk {i} of {part.name} killed "
                                f"{getattr(exc, 'allowed_failures', ALLOWED_FAILURES) + 1} "
                                "workers (Blender crashed or ran out of memory there)")
                        reason, where = _reason(exc)
                    seen = failures.setdefault((part.name, i), [])
                    if reason in seen or len(seen) + 1 >= MAX_ATTEMPTS:
                        raise BakeError(f"chunk {i} of {part.name} failed {len(seen) + 1} "
                                        f"times: {reason}")
                    seen.append(reason)
                    log(f"chunk {i} of {part.name} failed on {where}: {reason}; trying again")
                    attempts[(part.name, i)] += 1
                    ac.add(submit(part, i))
                    continue
                r = fut.result()
                w = workers.setdefault(r["worker"], {"host": r["host"], "chunks": 0, "rays": 0,
                                                     "busy_s": 0.0, "setup_s": 0.0})
                w["chunks"] += 1
                w["rays"] += r["rays"]
                w["busy_s"] += r["seconds"]
                w["setup_s"] += r["setup_s"]
                w["rays_per_s"] = w["rays"] / w["busy_s"] if w["busy_s"] > 0 else 0.0
                stats["workers"] = workers
                if check_cancel is not None:
                    check_cancel()
                yield part, i, r["rays"], r["seconds"], r["worker"]
        finally:
            if futures:
                client.cancel(list(futures))

