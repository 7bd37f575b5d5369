"""The Zenoh deployments of docs/DEPLOYMENT.md: every ``examples/zenoh/*.json5`` is started here.

Router and clients on loopback (TCP/TLS ports 13920-13939, the launcher's topology on
13840-13943; the files' own endpoints are
replaced, their paths to keys and dictionaries pointed at files made here, everything else as
shipped); the mesh of peers with multicast scouting in network namespaces (root and ``ip``,
else skipped), where the file is used unchanged.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from groundstation.router import Router, router_config
from onboard.errors import ConfigError
from onboard.transport.zenoh_transport import ZenohTransport, open_transport, router_endpoint
from sim_bridge import netns

pytestmark = pytest.mark.integration

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "zenoh"
ROOT = EXAMPLES.parents[1]


def _copy(name: str, tmp: Path, **paths: str) -> Path:
    """The example ``name`` in ``tmp`` with its placeholder paths replaced by ``paths``."""
    text = (EXAMPLES / name).read_text()
    for old, new in paths.items():
        assert old in text, (name, old)
        text = text.replace(old, new)
    out = tmp / name
    out.write_text(text)
    return out


def _exchange(pub: ZenohTransport, sub: ZenohTransport, key: str, n: int = 20,
              timeout_s: float = 20.0) -> int:
    got: list[bytes] = []
    ready = threading.Event()
    sub.subscribe(key, lambda _k, p: (got.append(p), ready.set()))
    deadline = time.monotonic() + timeout_s
    while not ready.is_set() and time.monotonic() < deadline:  # routes take a moment
        pub.publish(key, b"probe")
        time.sleep(0.05)
    got.clear()
    for k in range(n):
        pub.publish(key, str(k).encode())
        time.sleep(0.01)
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.02)
    return len([p for p in got if p != b"probe"])


def _clients(cfg: Path, port: int, scheme: str = "tcp", host: str = "127.0.0.1"
             ) -> tuple[ZenohTransport, ZenohTransport]:
    ep = [f"{scheme}/{host}:{port}"]
    return (ZenohTransport.open(config_file=str(cfg), connect=ep),
            ZenohTransport.open(config_file=str(cfg), connect=ep))


def test_every_example_is_tested_here():
    names = {p.name for p in EXAMPLES.glob("*.json5")}
    assert names == {"mesh-peer.json5", "router.json5", "client.json5", "router-usrpwd.json5",
                     "client-usrpwd.json5", "router-tls.json5", "client-tls.json5"}


@pytest.mark.timeout(200)
def test_swarm_gs_router_with_clients(tmp_path):
    """``swarm-gs router --zenoh-config router.json5``: two clients (client.json5) exchange
    messages through it; the router's session stops at --duration."""
    port = 13920
    proc = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "router", "--zenoh-config",
         str(EXAMPLES / "router.json5"), "--listen", f"tcp/127.0.0.1:{port}",
         "--duration", "120"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        a, b = _clients(EXAMPLES / "client.json5", port)
        try:
            assert _exchange(a, b, "deploy/router/test", timeout_s=60.0) == 20
        finally:
            a.close()
            b.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out[-2000:]
    assert f"listening on tcp/127.0.0.1:{port}" in out


@pytest.mark.timeout(120)
def test_router_with_user_password_admits_known_clients_only(tmp_path):
    users = tmp_path / "users.txt"
    shutil.copy(EXAMPLES / "users.txt", users)
    rcfg = _copy("router-usrpwd.json5", tmp_path, **{"/etc/swarm/zenoh/users.txt": str(users)})
    ccfg = EXAMPLES / "client-usrpwd.json5"
    port = 13921
    with Router(router_config(str(rcfg), [f"tcp/127.0.0.1:{port}"])):
        a, b = _clients(ccfg, port)
        try:
            assert _exchange(a, b, "deploy/usrpwd/test") == 20
        finally:
            a.close()
            b.close()
        # (the example keeps retrying for ever, as a vehicle waiting for its router should)
        wrong = _copy("client-usrpwd.json5", tmp_path,
                      **{"change-me-vehicle3": "not-the-password", "timeout_ms: -1":
                         "timeout_ms: 3000"})
        with pytest.raises(ConfigError, match="cannot open a session"):
            ZenohTransport.open(config_file=str(wrong), connect=[f"tcp/127.0.0.1:{port}"])


@pytest.mark.timeout(120)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_router_over_tls(tmp_path):
    """A CA and a router certificate made here (openssl): clients that trust the CA connect."""
    def ossl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=tmp_path, check=True, capture_output=True,
                       timeout=60)

    ossl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.crt",
         "-days", "2", "-subj", "/CN=swarm test CA")
    ossl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr",
         "-subj", "/CN=localhost")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ossl("x509", "-req", "-in", "router.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
         "-CAcreateserial", "-out", "router.crt", "-days", "2", "-extfile", "ext.cnf")
    rcfg = _copy("router-tls.json5", tmp_path, **{"/etc/swarm/tls/": f"{tmp_path}/"})
    ccfg = _copy("client-tls.json5", tmp_path, **{"/etc/swarm/tls/": f"{tmp_path}/"})
    port = 13922
    with Router(router_config(str(rcfg), [f"tls/localhost:{port}"])):
        a, b = _clients(ccfg, port, "tls", "localhost")
        try:
            assert _exchange(a, b, "deploy/tls/test") == 20
        finally:
            a.close()
            b.close()


def test_the_launchers_router_carries_clients_and_a_peer_of_the_plan():
    """``swarm-sim launch``'s topology on one machine: a router on the simulator's port of the
    plan (router_config with the session defaults), vehicles as clients of it
    (``open_transport(router=...)``), and a ground tool started on the port plan (a peer that
    connects to every role's port) reaching them through the router."""
    base = 13840
    ep = router_endpoint(base)
    assert ep == f"tcp/127.0.0.1:{base + 101}"
    with Router(router_config(None, [ep], lease_ms=1000)):
        a = open_transport(config_file=None, base_port=base, count=2, role=0, router=ep)
        b = open_transport(config_file=None, base_port=base, count=2, role=1, router=ep)
        tool = open_transport(config_file=None, base_port=base, count=2, role="monitor")
        try:
            assert _exchange(a, b, "deploy/launch/ab") == 20
            assert _exchange(a, tool, "deploy/launch/tool") == 20
            assert _exchange(tool, b, "deploy/launch/back") == 20
        finally:
            for t in (a, b, tool):
                t.close()


def test_a_client_of_a_router_takes_no_other_endpoints():
    with pytest.raises(ConfigError, match="no other endpoints"):
        ZenohTransport.open(router="tcp/127.0.0.1:13849", connect=["tcp/127.0.0.1:13848"])
    with pytest.raises(ConfigError, match="one of them"):
        open_transport(config_file=str(EXAMPLES / "client.json5"), base_port=None, count=0,
                       role="monitor", router="tcp/127.0.0.1:13849")
    with pytest.raises(ConfigError, match="lease-ms"):
        router_config(None, ["tcp/127.0.0.1:13849"], lease_ms=10)


def test_router_refuses_a_peer_configuration():
    with pytest.raises(ConfigError, match="expected \"router\""):
        router_config(str(EXAMPLES / "mesh-peer.json5"))


@pytest.mark.timeout(150)
@pytest.mark.skipif(netns.unavailable() is not None,
                    reason=f"network namespaces: {netns.unavailable()}")
def test_mesh_of_peers_with_multicast_scouting(tmp_path):
    """mesh-peer.json5 unchanged on three hosts of one radio network: they find each other."""
    peer = str(Path(__file__).with_name("netns_peer.py"))
    with netns.RadioNetwork(["v0", "v1", "v2"], state_dir=tmp_path / "state") as net:
        procs = {h: subprocess.Popen(
            net.wrap(h, [sys.executable, peer, "zenoh", str(EXAMPLES / "mesh-peer.json5"), h,
                         "30", *[x for x in net.hosts if x != h]]),
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for h in net.hosts}
        res = {}
        for h, p in procs.items():
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err[-2000:]
            res[h] = json.loads(out.strip().splitlines()[-1])
    for h, r in res.items():
        assert r["peers"] == 2, r
        assert all(r["heard"].get(x) == 150 for x in res if x != h), (h, r["heard"])
