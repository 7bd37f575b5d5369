"""Every process on its own network stack (``swarm-sim launch --netns``, sim_bridge.netns).

Linux as root with ``ip`` only (skipped otherwise, with the reason); the lossy kernel link only
where the kernel has ``tc netem`` (sch_netem). Everything runs inside namespaces the tests make
(any port there); nothing listens on the machine's own loopback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge import netns

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(netns.unavailable() is not None,
                       reason=f"network namespaces: {netns.unavailable()}"),
]

PEER = str(Path(__file__).with_name("netns_peer.py"))
ROOT = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _ours(tag: str) -> list[str]:
    return [n for n in netns.list_namespaces() if n.startswith(f"{netns.NS_PREFIX}{tag}-")]


def _peer(net: netns.RadioNetwork, host: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(net.wrap(host, [sys.executable, PEER, *args]), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen, timeout_s: float = 60.0) -> dict:
    out, err = p.communicate(timeout=timeout_s)
    assert p.returncode == 0, err[-2000:]
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture
def state_dir(tmp_path):
    return tmp_path / "state"


@pytest.mark.timeout(120)
def test_discovery_across_namespaces_without_endpoints_and_two_runs_apart(tmp_path, state_dir):
    """Three vehicles and the simulator, each in its namespace, find each other by Zenoh's
    multicast scouting alone; a second run on the same host names at the same time is a
    network apart (its peer hears nobody of the first, nobody hears it)."""
    a = netns.RadioNetwork(["sim", "v0", "v1", "v2"], state_dir=state_dir)
    b = netns.RadioNetwork(["v0"], state_dir=state_dir)
    assert a.tag != b.tag and not set(a.namespaces()) & set(b.namespaces())
    with a, b:
        assert set(_ours(a.tag)) == set(a.namespaces()) and (state_dir / f"{a.tag}.json").exists()
        cfgs = {h: a.zenoh_config(h, lease_ms=1000, path=tmp_path / f"{h}.json5")
                for h in a.hosts}
        cfg = json.loads(cfgs["v0"].read_text().split("\n", 1)[1])
        assert "connect" not in cfg and cfg["scouting"]["multicast"]["enabled"]  # no endpoints
        assert cfg["listen"]["endpoints"] == [f"tcp/{a.hosts['v0'].address}:7447"]
        names = ["sim", "v0", "v1", "v2"]
        procs = {h: _peer(a, h, "zenoh", str(cfgs[h]), h, "15", *[x for x in names if x != h])
                 for h in names}
        bcfg = b.zenoh_config("v0", lease_ms=1000, path=tmp_path / "b.json5")
        other = _peer(b, "v0", "zenoh", str(bcfg), "b0", "4")
        res = {h: _result(p) for h, p in procs.items()}
        lonely = _result(other)
    for h, r in res.items():
        assert r["peers"] == 3, r
        assert all(r["heard"].get(x, 0) == 150 for x in names if x != h), (h, r["heard"])
        assert "b0" not in r["heard"]
    assert lonely["heard"] == {} and lonely["peers"] == 0
    assert _ours(a.tag) == [] and _ours(b.tag) == []
    assert not list(state_dir.glob("*.json"))


@pytest.mark.timeout(120)
def test_lossy_kernel_link(tmp_path, state_dir):
    """netem on vehicle 0's radio (20 ms +- 5 ms, 5 % loss): datagrams to another vehicle are
    lost at that rate and Zenoh's messages arrive late by the delay (TCP retransmits the lost
    ones); the simulator's address (the autopilot link) is exempt."""
    with netns.RadioNetwork(["sim", "v0", "v1"], state_dir=state_dir) as net:
        reason = netns.netem_unavailable(net.hub)
        if reason:
            pytest.skip(reason)
        net.apply_netem("v0", netns.Netem(delay_ms=20.0, jitter_ms=5.0, loss=0.05))
        qdiscs = subprocess.run(["tc", "-n", net.hosts["v0"].netns, "qdisc", "show"],
                                capture_output=True, text=True, check=True).stdout
        assert "netem" in qdiscs and "loss 5%" in qdiscs
        recv = _peer(net, "v1", "udp-recv", "9000", "1.0")
        assert json.loads(recv.stdout.readline())["ready"]
        _result(_peer(net, "v0", "udp-send", net.hosts["v1"].address, "9000", "1000"))
        got = _result(recv)["received"]
        assert 900 <= got <= 990, got  # 5 % of 1000, 4.5 standard deviations either side
        cfgs = {h: net.zenoh_config(h, lease_ms=1000, path=tmp_path / f"{h}.json5")
                for h in net.hosts}
        procs = {h: _peer(net, h, "zenoh", str(cfgs[h]), h, "15",
                          *[x for x in net.hosts if x != h]) for h in net.hosts}
        res = {h: _result(p) for h, p in procs.items()}
    d_v1 = res["v1"]["delay_ms"]["v0"]
    d_sim = res["sim"]["delay_ms"]["v0"]
    assert 15.0 <= d_v1[len(d_v1) // 2] <= 35.0, d_v1[len(d_v1) // 2]
    assert d_sim[len(d_sim) // 2] < 10.0
    assert res["v0"]["delay_ms"]["v1"][len(res["v0"]["delay_ms"]["v1"]) // 2] < 10.0
    assert _ours(net.tag) == []


def _launch(out: Path, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", "empty",
            "--netns", "--no-report", "--quiet", "--out", str(out), *extra]
    return subprocess.Popen(argv, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def _wait(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.1)


@pytest.mark.timeout(300)
def test_launch_three_vehicles_in_namespaces_lockstep(tmp_path):
    """``swarm-sim launch --netns``: three vehicles, the ground station, the recorder and the
    simulator on hosts of their own fly a short mission in lockstep; nothing is left after."""
    out = tmp_path / "run"
    p = _launch(out, "-n", "3", "--lockstep", "--set", "goal.center=[6.0, 0.0]")
    log_text, _ = p.communicate(timeout=280)
    assert p.returncode == 0, log_text[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] and summary["collisions"] == []
    assert sorted(summary["arrived"]) == [0, 1, 2]
    assert summary["messages"]["received"] > 0 and summary["messages"]["rejected_auth"] == 0
    info = json.loads((out / "netns.json").read_text())
    assert set(info["hosts"]) == {"sim", "rec", "gs", "v0", "v1", "v2"}
    assert len({h["address"] for h in info["hosts"].values()}) == 6
    for i in range(3):  # each vehicle's MAVLink came from the simulator's host
        assert "connected to px4 autopilot" in (out / "logs" / f"onboard{i}.log").read_text()
    assert _ours(info["tag"]) == []
    assert not (netns.STATE_DIR / f"{info['tag']}.json").exists()


@pytest.mark.timeout(400)
def test_sigkilled_launcher_leaves_namespaces_that_netns_clean_removes(tmp_path):
    out = tmp_path / "run"
    p = _launch(out, "-n", "2", "--lockstep")
    try:
        _wait(lambda: (out / "netns.json").exists(), 150, "the run's namespaces")
        tag = json.loads((out / "netns.json").read_text())["tag"]
        _wait(lambda: (out / "logs" / "onboard1.log").exists() and len(_ours(tag)) == 6,
              150, "the run's processes")
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    assert len(_ours(tag)) == 6  # sim, rec, gs, v0, v1, hub: nobody removed them
    res = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "netns-clean"], env=_env(),
                         capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stderr
    assert _ours(tag) == []
    assert not (netns.STATE_DIR / f"{tag}.json").exists()
    # and a second clean finds nothing of it
    res = subprocess.run([sys.executable, "-m", "sim_bridge.netns", str(out)],
                         env=_env(), capture_output=True, text=True, timeout=150)
    assert res.returncode == 0 and "0 namespace(s) removed" in res.stderr


@pytest.mark.timeout(120)
def test_kernel_radio_is_refused_clearly_where_it_cannot_run(tmp_path):
    """Without --netns a kernel radio is refused before anything starts; on a kernel without
    netem the run fails with the reason and removes what it had made."""
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario",
                          "empty", "-n", "2", "--set", "radio.mode=kernel", "--out", str(out)],
                         env=_env(), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "needs swarm-sim launch --netns" in res.stderr
    with netns.RadioNetwork(["v0"], state_dir=tmp_path / "state") as net:
        reason = netns.netem_unavailable(net.hub)
    if reason is None:
        pytest.skip("this kernel has netem: the refusal for a missing netem cannot be shown")
    p = _launch(out, "-n", "2", "--set", "radio.mode=kernel")
    text, _ = p.communicate(timeout=100)
    assert p.returncode == 2 and "netem" in text, text[-2000:]
    tag = json.loads((out / "netns.json").read_text())["tag"]
    assert _ours(tag) == []


@pytest.mark.timeout(300)
def test_kernel_radio_flight_real_time(tmp_path):
    """Three vehicles in real time on a kernel radio of 20 ms +- 5 ms and 5 % loss."""
    with netns.RadioNetwork(["v0"], state_dir=tmp_path / "state") as net:
        reason = netns.netem_unavailable(net.hub)
    if reason:
        pytest.skip(reason)
    out = tmp_path / "run"
    p = _launch(out, "-n", "3", "--set", "goal.center=[6.0, 0.0]", "--set", "radio.mode=kernel",
                "--set", "radio.latency_s=0.02", "--set", "radio.jitter_s=0.005",
                "--set", "radio.loss_probability=0.05")
    text, _ = p.communicate(timeout=280)
    assert p.returncode == 0, text[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] and summary["collisions"] == []
    assert "kernel radio: tc netem" in text
    assert _ours(json.loads((out / "netns.json").read_text())["tag"]) == []
