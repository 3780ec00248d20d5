"""The bake on a Dask cluster (issue 7): local:N workers, identical to the single-process bake,
killed workers, a killed client, failing chunks, an unreachable cache folder."""

import json
import os
import shutil
import signal
import time

import bpy
import numpy as np
import pytest

pytest.importorskip("distributed")

from pvrt.addon import bake, bake_cache, cli, directions, pipeline  # noqa: E402
from pvrt.addon import distributed as pvrt_dask  # noqa: E402

SETTINGS = dict(directions=64, samples=1, heldout=8, heldout_samples=2, seed=5)
CHUNK_RAYS = 1000


def _bake_kwargs():
    return dict(directions=directions.fibonacci_sphere(SETTINGS["directions"]),
                samples=SETTINGS["samples"], seed=SETTINGS["seed"], chunk_rays=CHUNK_RAYS,
                heldout=directions.heldout_directions(SETTINGS["heldout"]),
                heldout_samples=SETTINGS["heldout_samples"], log=lambda m: None)


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A phantom .blend (16^3, <= 300 vertices) and its single-process bake."""
    root = tmp_path_factory.mktemp("template")
    blend = root / "ph" / "ph.blend"
    assert cli.main(["import", "phantom:16", "-o", str(blend), "--max-vertices", "300"]) == 0
    single = root / "single"
    shutil.copytree(blend.parent, single)
    path = cli._open(str(single / "ph.blend"))
    bake.bake_scene(cache_dir=pipeline.bake_dir(path), **_bake_kwargs())
    reference = bake_cache.load_result(pipeline.bake_dir(path))
    assert reference.stats == {} and len(reference.packed) > 8 * CHUNK_RAYS
    return blend.parent, reference, pipeline.bake_dir(path)


def _copy(template, tmp_path, name="b"):
    dest = tmp_path / name
    shutil.copytree(template[0], dest)
    return dest / "ph.blend"


def _same_chunks(cache_a, cache_b):
    a = sorted(p.name for p in cache_a.glob("*.0*.npy"))
    b = sorted(p.name for p in cache_b.glob("*.0*.npy"))
    assert a == b and len(a) >= 8
    for name in a:
        np.testing.assert_array_equal(np.load(cache_a / name), np.load(cache_b / name))


@pytest.fixture(scope="module")
def client():
    with pvrt_dask.connect("local:2") as c:
        yield c


def _pids(client):
    return client.run(os.getpid)


def test_cli_local2_identical_to_single_process(template, tmp_path, capsys):
    blend = _copy(template, tmp_path)
    code = cli.main(["bake", str(blend), "--directions", "64", "--heldout", "8",
                     "--heldout-samples", "2", "--seed", "5", "--chunk-rays", str(CHUNK_RAYS),
                     "--cluster", "local:2"])
    out, err = capsys.readouterr()
    assert code == 0, err
    figures = json.loads(out.strip().splitlines()[-1])
    assert figures["chunks"] >= 9 and figures["rays_rendered"] == figures["rays"]
    assert figures["cluster"].startswith("tcp://")
    workers = figures["workers"]
    assert len(workers) == 2, workers            # both got work
    assert sum(w["chunks"] for w in workers.values()) == figures["chunks"]
    assert all(w["rays_per_s"] > 0 for w in workers.values())
    progress = [json.loads(line.split(" ", 1)[1]) for line in err.splitlines()
                if line.startswith("PVRT-PROGRESS ")]
    assert len(progress) == figures["chunks"]
    assert progress[-1]["done"] == progress[-1]["total"] == figures["rays"]
    assert all("eta_s" in p and p["rays_per_s"] > 0 for p in progress)
    if figures["dashboard"]:
        assert f"dashboard {figures['dashboard']}" in err
    _same_chunks(template[2], pipeline.bake_dir(blend))
    got = bake_cache.load_result(pipeline.bake_dir(blend))
    np.testing.assert_array_equal(got.packed, template[1].packed)
    np.testing.assert_array_equal(got.heldout.packed, template[1].heldout.packed)


def test_sigkilled_worker_chunk_reruns_identically(template, tmp_path, client):
    blend = _copy(template, tmp_path)
    path = cli._open(str(blend))
    pids = _pids(client)
    killed = {}

    def kill_one(done, total, info):
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys and w in pids]
        victim = busy[0] if busy else next(iter(pids))
        killed.update(worker=victim, pid=pids[victim], busy=bool(busy))
        os.kill(pids[victim], signal.SIGKILL)

    result = bake.bake_scene(cache_dir=pipeline.bake_dir(path),
                             render_chunks=pvrt_dask.on_cluster(client),
                             progress=kill_one, **_bake_kwargs())
    assert killed and killed["busy"], killed
    with pytest.raises(ProcessLookupError):
        os.kill(killed["pid"], 0)
    assert result.stats["rays_rendered"] == result.stats["rays"]
    _same_chunks(template[2], pipeline.bake_dir(path))
    np.testing.assert_array_equal(result.packed, template[1].packed)
    np.testing.assert_array_equal(result.heldout.packed, template[1].heldout.packed)
    client.wait_for_workers(2, timeout=60)      # the nanny restarted it


def test_editable_colours_bake_on_the_cluster_equals_the_local_one(template, tmp_path, client):
    """Workers set each pass's element colours on their own copy of the volume's ramp."""
    local = cli._open(str(_copy(template, tmp_path, "local")))
    kw = dict(_bake_kwargs(), editable_colours=True)
    want = bake.bake_scene(cache_dir=pipeline.bake_dir(local), **kw)
    path = cli._open(str(_copy(template, tmp_path, "cluster")))
    got = bake.bake_scene(cache_dir=pipeline.bake_dir(path),
                          render_chunks=pvrt_dask.on_cluster(client), **kw)
    assert got.stats["colour_passes"] == 2 and got.packed.shape[1] == got.ramp.n_elements + 1
    _same_chunks(pipeline.bake_dir(local), pipeline.bake_dir(path))
    np.testing.assert_array_equal(got.packed, want.packed)
    np.testing.assert_array_equal(got.heldout.packed, want.heldout.packed)


class _ClientDied(Exception):
    pass


def _settle(client, timeout=60.0):
    """Wait until tasks that were already running have finished their chunk.

    The scheduler forgets a cancelled task at once, but the worker thread rendering it
    runs on and writes its chunk, so ask the workers what still occupies a thread.
    """
    def running(dask_worker):  # local, so that it is pickled by value for the workers
        return len(dask_worker.state.all_running_tasks)

    deadline = time.time() + timeout
    while any(client.run(running).values()):
        assert time.time() < deadline, "dask workers still busy after the bake stopped"
        time.sleep(0.05)


def test_killed_client_resumes_and_failing_chunk_stops(template, tmp_path, client):
    blend = _copy(template, tmp_path)
    path = cli._open(str(blend))
    cache = pipeline.bake_dir(path)

    def die(done, total):
        raise _ClientDied()

    with pytest.raises(_ClientDied):
        bake.bake_scene(cache_dir=cache, render_chunks=pvrt_dask.on_cluster(client), progress=die, **_bake_kwargs())
    _settle(client)
    done = sorted(p.name for p in cache.glob("main.0*.npy"))
    index = json.loads((cache / "index.json").read_text())
    chunks = index["parts"]["main"]["n_chunks"] + index["parts"]["heldout"]["n_chunks"]
    assert 1 <= len(done) < index["parts"]["main"]["n_chunks"], done

    # a chunk whose file cannot be written fails the same way twice: the bake stops with it
    missing = next(i for i in range(index["parts"]["main"]["n_chunks"])
                   if bake_cache.BakeCache.chunk_name("main", i) not in done)
    blocker = cache / bake_cache.BakeCache.chunk_name("main", missing)
    blocker.mkdir()
    with pytest.raises(bake.BakeError) as info:
        bake.bake_scene(cache_dir=cache, render_chunks=pvrt_dask.on_cluster(client), resume=True, **_bake_kwargs())
    msg = str(info.value)
    assert "\n" not in msg
    assert f"chunk {missing} of main failed 2 times" in msg and "Is a directory" in msg, msg
    blocker.rmdir()
    _settle(client)

    # resumed: only the missing chunks are submitted, and the result is the same
    reused = len(list(cache.glob("*.0*.npy")))
    result = bake.bake_scene(cache_dir=cache, render_chunks=pvrt_dask.on_cluster(client), resume=True, **_bake_kwargs())
    st = result.stats
    assert st["status"] == "resumed" and st["chunks_reused"] == reused >= 1
    assert sum(w["chunks"] for w in st["workers"].values()) == chunks - reused
    assert st["rays_rendered"] < st["rays"]
    np.testing.assert_array_equal(result.packed, template[1].packed)
    np.testing.assert_array_equal(result.heldout.packed, template[1].heldout.packed)


def _set_env(key, value):
    import os

    if value is None:
        os.environ.pop(key, None)
    else:
        os.environ[key] = value


def test_unreachable_cache_fails_clearly(template, tmp_path, client):
    blend = _copy(template, tmp_path)
    path = cli._open(str(blend))
    cache = pipeline.bake_dir(path)
    elsewhere = tmp_path / "worker-local"
    elsewhere.mkdir()
    # the workers see another folder at the cache's path, as on a machine without the share
    set_env = pvrt_dask._detached(_set_env)
    client.run(set_env, "PVRT_PATH_MAP", f"{cache.resolve()}={elsewhere}")
    try:
        with pytest.raises(bake.BakeError) as info:
            bake.bake_scene(cache_dir=cache, render_chunks=pvrt_dask.on_cluster(client), **_bake_kwargs())
    finally:
        client.run(set_env, "PVRT_PATH_MAP", None)
    msg = str(info.value)
    assert "\n" not in msg and "not shared" in msg and str(elsewhere) in msg, msg
    assert not list(cache.glob("main.0*.npy"))           # nothing was rendered
    assert not list(cache.glob(".probe-*")) and not list(elsewhere.iterdir())


def test_unsaved_file_and_bad_cluster_spec(tmp_path):
    with pytest.raises(bake.BakeError, match="local:N"):
        pvrt_dask.parse_cluster("local:0")
    assert pvrt_dask.parse_cluster("10.0.0.5:8786") == ("address", "tcp://10.0.0.5:8786")
    assert pvrt_dask.map_path("/mnt/a/b/c", "/mnt/a=/share;/x=/y") == "/share/b/c"
    assert pvrt_dask.map_path("/mnt/ab", "/mnt/a=/share") == "/mnt/ab"


def test_preferences_cluster_address_reaches_the_background_bake():
    from pvrt.operators import jobs, preferences

    cls = preferences.PVRT_AddonPreferences
    package = preferences.__package__.rsplit(".", 1)[0]
    assert cls.bl_idname == package
    registered = cls.is_registered          # once operators/__init__.py registers it
    if not registered:
        bpy.utils.register_class(cls)
    try:
        prefs = bpy.context.preferences.addons[package].preferences
        prefs.cluster_address = ""
        assert "--cluster" not in jobs._bake_args(bpy.context.scene.pvrt, "/x.blend")
        prefs.cluster_address = " tcp://farm:8786 "
        args = jobs._bake_args(bpy.context.scene.pvrt, "/x.blend")
        assert args[-2:] == ["--cluster", "tcp://farm:8786"]
        prefs.cluster_address = ""
    finally:
        if not registered:
            bpy.utils.unregister_class(cls)
