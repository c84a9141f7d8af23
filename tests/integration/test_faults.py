"""Faults with real processes: kill -9 of each service and the router, corrupt files, a full disk.

The invariant everywhere: what the replay acknowledged (made durable) survives, and what an actor
published is stored exactly once (`lost == 0`, `total_inserted == sum(published)`).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.integration.conftest import ROOT, StatsWatch, config_over, wait_until

FAST = {"agent": {"error_buffer": 1e9}, "replay": {"commit_interval_s": 0.5},
        "actor": {"publish_batch": 16, "publish_interval_s": 0.1}}


def _config(tmp_path, endpoint, run, **sections):
    return config_over(FAST, tmp_path, endpoint, run, **sections)


def _stop_actors_and_check_nothing_lost(services, watch, actors: dict):
    """Stop the actors gracefully; every row they published is stored once, none lost."""
    for proc in actors.values():
        assert services.stop(proc) == 0
    published = sum(watch.get("actor", sid)["published"] for sid in actors)
    watch.wait(lambda w: w.get("replay")["total_inserted"] == published, 20,
               f"replay to hold all {published} published transitions")
    final = watch.get("replay")
    assert final["lost"] == 0 and final["missing"] == 0, final
    return final, published


def test_replay_kill_9_loses_nothing_and_actors_resend(tmp_path, endpoint, router, services):
    config = _config(tmp_path, endpoint, "rk")
    watch = StatsWatch(router, "rk")
    replay = services.start("replay", config, endpoint)
    actors = {sid: services.start("actor", config, endpoint, sid) for sid in ("0", "1")}
    watch.wait(lambda w: w.get("replay")["size"] >= 300 and w.get("replay")["not_durable"] < 200, 120,
               "replay to store 300 transitions")
    before = watch.get("replay")
    replay.kill()
    replay.wait()
    killed_at = time.monotonic()
    time.sleep(1.5)  # the actors publish into the void meanwhile
    services.start("replay", config, endpoint, resume=True)
    watch.wait(lambda w: w.get("replay")["epoch"] != before["epoch"] and w.get("replay")["missing"] == 0
               and w.get("replay")["size"] > before["size"], 60, "the restarted replay to catch up")
    recovered_s = time.monotonic() - killed_at
    after = watch.get("replay")
    assert after["recovered_from_log"] >= before["size"] - before["not_durable"]
    assert after["size"] >= before["size"]
    final, published = _stop_actors_and_check_nothing_lost(services, watch, actors)
    resent = sum(watch.get("actor", sid)["resent"] for sid in actors)
    assert resent > 0  # the rows published while no replay listened came back through the resend
    print(f"replay kill -9: size before {before['size']}, restored {after['recovered_from_log']} from the log, "
          f"caught up {recovered_s:.1f} s after the kill; published {published}, resent {resent}, "
          f"duplicates dropped {final['duplicates']}, lost {final['lost']}")


def test_router_restart_the_services_reconnect_and_nothing_is_lost(tmp_path, endpoint, services):
    config = _config(tmp_path, endpoint, "rr")
    log = open(tmp_path / "router.log", "ab")

    def start_router():
        p = subprocess.Popen([sys.executable, "-m", "mac.cli", "router", "--listen", endpoint], cwd=ROOT,
                             stdout=log, stderr=subprocess.STDOUT)
        services.procs.append(p)
        return p

    from common.wire import bus

    router_proc = start_router()
    time.sleep(2.0)
    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    actors = {"0": services.start("actor", config, endpoint, "0")}
    with bus.open_session(mode="client", connect=[endpoint]) as session:
        watch = StatsWatch(session, "rr")
        watch.wait(lambda w: w.get("learner")["updates"] > 0 and w.get("replay")["size"] > 128, 120, "training")
        before = {"inserted": watch.get("replay")["total_inserted"], "updates": watch.get("learner")["updates"]}
        router_proc.kill()
        router_proc.wait()
        time.sleep(2.0)
        t0 = time.monotonic()
        start_router()
        watch.wait(lambda w: w.get("replay")["total_inserted"] > before["inserted"] + 64
                   and w.get("learner")["updates"] > before["updates"] + 10, 60, "training to go on")
        back_s = time.monotonic() - t0
        assert replay.poll() is None and learner.poll() is None and actors["0"].poll() is None
        final, published = _stop_actors_and_check_nothing_lost(services, watch, actors)
    print(f"router restart: training went on {back_s:.1f} s after the new router started; published "
          f"{published}, lost {final['lost']}, duplicates {final['duplicates']}")


def _two_generations(tmp_path, endpoint, services, run):
    """A replay and a learner stopped twice: current and previous generations of snapshot and checkpoint."""
    config = _config(tmp_path, endpoint, run)
    from common.wire import bus

    with bus.open_session(mode="router", listen=[endpoint]) as router:
        watch = StatsWatch(router, run)
        for resume in (False, True):
            replay = services.start("replay", config, endpoint, resume=resume)
            learner = services.start("learner", config, endpoint, resume=resume)
            actor = services.start("actor", config, endpoint, "0")
            watch.wait(lambda w, pid=learner.pid: w.get("learner")["updates"] > 0 and w.get("learner")["pid"] == pid,
                       120, "learner updates")
            for p in (actor, learner, replay):
                assert services.stop(p) == 0
    return config, tmp_path / "runs" / run


def test_corrupt_and_truncated_files_are_set_aside_and_the_previous_generation_used(tmp_path, endpoint, services):
    config, run = _two_generations(tmp_path, endpoint, services, "cf")
    ckpt, snap = run / "learner" / "checkpoint.pt", run / "replay" / "replay.npz"
    assert (run / "learner" / "checkpoint.pt.prev").exists() and (run / "replay" / "replay.npz.prev").exists()
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])  # truncated
    snap.write_bytes(b"\x00garbage" * 1000)  # corrupt
    (run / "learner" / ".checkpoint.pt.abc.tmp").write_bytes(b"x" * 1000)  # left by a killed writer
    from common.wire import bus

    with bus.open_session(mode="router", listen=[endpoint]) as router:
        watch = StatsWatch(router, "cf")
        replay = services.start("replay", config, endpoint, resume=True)
        learner = services.start("learner", config, endpoint, resume=True)
        watch.wait(lambda w: w.get("learner")["pid"] == learner.pid and w.get("replay")["pid"] == replay.pid, 60,
                   "both services up")
        assert watch.get("replay")["size"] > 0  # the previous snapshot's rows
    assert "checkpoint.pt.prev" in services.log("learner") and "moved aside" in services.log("learner")
    assert "replay.npz.prev" in services.log("replay")
    assert len(list((run / "learner").glob("checkpoint.pt.corrupt-*"))) == 1
    assert len(list((run / "replay").glob("replay.npz.corrupt-*"))) == 1
    assert not (run / "learner" / ".checkpoint.pt.abc.tmp").exists()


def test_with_no_loadable_checkpoint_the_learner_refuses_clearly(tmp_path, endpoint, router, services):
    config = _config(tmp_path, endpoint, "nl")
    folder = tmp_path / "runs" / "nl" / "learner"
    folder.mkdir(parents=True)
    (folder / "checkpoint.pt").write_bytes(b"not a checkpoint")
    learner = services.start("learner", config, endpoint, resume=True)
    assert learner.wait(60) != 0
    text = services.log("learner")
    assert "could not be loaded" in text and "Start without --resume" in text
    assert list(folder.glob("checkpoint.pt.corrupt-*"))


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None, reason="needs root to mount a small tmpfs")
def test_a_full_disk_is_counted_and_survived(tmp_path, endpoint, router, services):
    config = _config(tmp_path, endpoint, "fd", learner={"checkpoint_interval_s": 1.0},
                     replay={"snapshot_interval_s": 0})
    run = tmp_path / "runs" / "fd"
    run.mkdir(parents=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(run)], check=True)
    try:
        filler = run / "filler"
        st = os.statvfs(run)
        with open(filler, "wb") as fh:  # leave a few KiB: directories and tiny files still fit
            fh.write(b"\0" * (st.f_bavail * st.f_frsize - 16 * 1024))
        watch = StatsWatch(router, "fd")
        replay = services.start("replay", config, endpoint)
        learner = services.start("learner", config, endpoint)
        actors = {"0": services.start("actor", config, endpoint, "0")}
        watch.wait(lambda w: w.get("replay")["persist_errors"] > 0 and w.get("learner")["persist_errors"] > 0
                   and w.get("learner")["updates"] > 0, 120, "disk errors counted by replay and learner")
        full = watch.get("replay")
        assert full["not_durable"] > 0  # nothing is called durable that is not on disk
        pids = (replay.pid, learner.pid)
        filler.unlink()  # space again: the replay heals with a snapshot, the learner checkpoints
        watch.wait(lambda w: (run / "replay" / "replay.npz").exists() and (run / "learner" / "checkpoint.pt").exists()
                   and w.get("replay")["not_durable"] < 200, 60, "snapshot and checkpoint once there is space")
        assert replay.poll() is None and learner.poll() is None
        assert (watch.get("replay")["pid"], watch.get("learner")["pid"]) == pids
        final, published = _stop_actors_and_check_nothing_lost(services, watch, actors)
        assert services.stop(learner) == 0 and services.stop(replay) == 0
        print(f"full disk: replay persist_errors {final['persist_errors']}, learner "
              f"{watch.get('learner')['persist_errors']}; published {published}, lost {final['lost']}")
    finally:
        for p in services.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()
        subprocess.run(["umount", "-l", str(run)], check=False)


def test_a_planted_checkpoint_that_would_run_code_is_refused(tmp_path, endpoint, router, services):
    import pickle

    class Payload:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    config = _config(tmp_path, endpoint, "pc")
    folder = tmp_path / "runs" / "pc" / "learner"
    folder.mkdir(parents=True)
    (folder / "checkpoint.pt").write_bytes(pickle.dumps({"ddpg": Payload()}))
    learner = services.start("learner", config, endpoint, resume=True)
    assert learner.wait(60) != 0
    assert not (tmp_path / "pwned").exists()  # weights_only: nothing ran
    assert "could not be loaded" in services.log("learner")


def test_a_reward_of_3e38_is_rejected_and_the_learner_keeps_its_pid_and_finite_weights(tmp_path, endpoint, router,
                                                                                          services):
    import numpy as np
    import zenoh

    from common.agent.spec import OBS_DIM
    from common.wire import protocol

    config = _config(tmp_path, endpoint, "big", agent={"min_size_to_sample": 64})
    watch = StatsWatch(router, "big")
    services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    watch.wait(lambda w: w.get("replay")["size"] == 0 and w.get("learner")["pid"] == learner.pid, 60, "services up")
    keys = protocol.Keys("big")
    rng = np.random.default_rng(0)
    good = protocol.TransitionBatch.zeros(128, OBS_DIM)
    good.obs[:] = rng.normal(size=good.obs.shape)
    bad = protocol.TransitionBatch.zeros(8, OBS_DIM)
    bad.reward[:] = 3e38
    versions = []
    router.declare_subscriber(keys.weights, lambda s: versions.append(protocol.decode_weights(s.payload.to_bytes())))
    for batch in (bad, good):
        router.put(keys.transitions("0"), protocol.encode_transitions("0", batch),
                   congestion_control=zenoh.CongestionControl.BLOCK)
    watch.wait(lambda w: w.get("replay")["rejected"] == 1 and w.get("learner")["updates"] > 20, 60,
               "the bad batch rejected and the learner updating on the good one")
    assert learner.poll() is None and watch.get("learner")["pid"] == learner.pid
    wait_until(lambda: versions, 10, "weights")
    _, tensors = versions[-1]
    assert all(np.isfinite(t).all() for t in tensors.values())
    assert watch.get("replay")["total_inserted"] == 128


def test_a_snapshot_or_checkpoint_of_another_config_is_refused_clearly_and_kept(tmp_path, endpoint, router,
                                                                                 services):
    """Item 12b: resumed under another capacity (replay) or hidden sizes (learner), the service says why once
    and exits with EX_CONFIG (78: the supervisor need not retry); the files are whole, so they are not set aside."""
    import numpy as np
    import zenoh

    from common.agent.spec import OBS_DIM
    from common.persist import EXIT_CONFIG
    from common.wire import protocol

    config = _config(tmp_path, endpoint, "mm")
    watch = StatsWatch(router, "mm")
    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid and w.get("learner")["pid"] == learner.pid, 60, "up")
    batch = protocol.TransitionBatch.zeros(32, OBS_DIM)
    batch.obs[:] = np.random.default_rng(0).normal(size=batch.obs.shape)
    router.put(protocol.Keys("mm").transitions("0"), protocol.encode_transitions("0", batch),
               congestion_control=zenoh.CongestionControl.BLOCK)
    watch.wait(lambda w: w.get("replay")["size"] == 32, 30, "rows stored")
    assert services.stop(learner) == 0 and services.stop(replay) == 0
    run = tmp_path / "runs" / "mm"
    snap, ckpt = run / "replay" / "replay.npz", run / "learner" / "checkpoint.pt"
    assert snap.exists() and ckpt.exists()
    other = _config(tmp_path, endpoint, "mm", agent={"capacity": 30000, "hidden": [64, 64]})
    replay = services.start("replay", other, endpoint, resume=True)
    learner = services.start("learner", other, endpoint, resume=True)
    assert replay.wait(60) == EXIT_CONFIG and learner.wait(60) == EXIT_CONFIG
    assert "capacity 20000 (config: 30000)" in services.log("replay") and "refusing to start" in services.log("replay")
    text = services.log("learner")
    assert "does not fit the run's config" in text and "hidden" in text and "Traceback" not in text
    assert snap.exists() and ckpt.exists()
    assert not list(run.glob("*/*.corrupt-*"))
