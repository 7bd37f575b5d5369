"""Pure parts of the namespace network and the kernel radio: names, addresses, the tc commands,
what the application radio still applies, and the scenario's radio mode."""

from __future__ import annotations

import json

import pytest

from onboard.errors import ConfigError
from onboard.scenario import RadioConfig, load_scenario
from onboard.transport.radio import RadioModel, application_radio
from sim_bridge import netns
from sim_bridge.launcher import LaunchOptions

pytestmark = pytest.mark.unit


def test_names_addresses_and_lengths():
    hosts = ["sim", "gs", "rec", *(netns.vehicle_host(i) for i in range(64))]
    a, b = netns.RadioNetwork(hosts), netns.RadioNetwork(hosts)
    assert a.tag != b.tag and a.tag.startswith("sw") and len(a.tag) == 8
    assert a.hosts["sim"].address.endswith(".1") and a.hosts["v63"].address.endswith(".73")
    assert len({h.address for h in a.hosts.values()}) == len(hosts)
    assert all(h.netns.startswith(f"swarmns-{a.tag}-") for h in a.hosts.values())
    assert max(len(h.link) for h in a.hosts.values()) <= 15  # the kernel's limit
    assert a.namespaces()[-1] == a.hub == f"swarmns-{a.tag}-hub"
    assert a.wrap("v3", ["prog", "-x"]) == ["ip", "netns", "exec", a.hosts["v3"].netns,
                                             "prog", "-x"]
    with pytest.raises(ConfigError, match=r"v0\.\.v63"):
        netns.RadioNetwork(["v64"])
    with pytest.raises(ConfigError, match="tag"):
        netns.RadioNetwork(["sim"], tag="other")


def test_child_hosts():
    assert netns.child_host("onboard12") == "v12"
    assert netns.child_host("recorder") == "rec"
    assert netns.child_host("gs") == "gs"
    assert netns.child_host("anything") == "sim"


def test_zenoh_config_has_no_endpoints_of_others():
    cfg = json.loads(netns.zenoh_peer_config("10.1.2.11", lease_ms=20000).split("\n", 1)[1])
    assert cfg["mode"] == "peer" and "connect" not in cfg
    assert cfg["listen"]["endpoints"] == ["tcp/10.1.2.11:7447"]
    assert cfg["scouting"]["multicast"]["enabled"] and cfg["scouting"]["multicast"]["interface"] == "radio0"
    assert cfg["transport"]["link"]["tx"]["lease"] == 20000
    assert cfg["transport"]["shared_memory"]["enabled"] is False


def test_netem_from_radio_and_commands():
    radio = RadioConfig(mode="kernel", latency_s=0.02, jitter_s=0.005, loss_probability=0.05,
                        rate_kbit=2000.0)
    spec = netns.Netem.from_radio(radio)
    assert spec.args() == ["limit", "10000", "delay", "20.000ms", "5.000ms",
                           "loss", "random", "5.0000%"]
    cmds = netns.netem_commands("ns-x", spec, ["10.0.0.1", "10.0.0.3"])
    text = [" ".join(c) for c in cmds]
    assert text[0] == "tc -n ns-x qdisc add dev radio0 root handle 1: htb default 10"
    assert "classid 1:10 htb rate 2000kbit" in text[1] and "rate 10gbit" in text[2]
    assert "parent 1:10 handle 10: netem limit 10000 delay 20.000ms 5.000ms" in text[3]
    assert text[4].endswith("match ip dst 10.0.0.1/32 flowid 1:20")
    assert text[5].endswith("match ip dst 10.0.0.3/32 flowid 1:20")
    # burst loss: netem's Gilbert-Elliott model with the application radio's parameters
    ge = netns.Netem.from_radio(RadioConfig(burst_loss_probability=0.2, mean_burst_length=4.0,
                                            loss_probability=0.01, duplicate_probability=0.1))
    assert ge.args()[2:] == ["loss", "gemodel", "6.2500%", "25.0000%", "100%", "1.0000%",
                             "duplicate", "10.0000%"]


def test_kernel_mode_leaves_only_geometry_to_the_application():
    radio = RadioConfig(mode="kernel", latency_s=0.02, jitter_s=0.005, loss_probability=0.5,
                        burst_loss_probability=0.3, duplicate_probability=0.2)
    app = application_radio(radio)
    assert (app.loss_probability, app.latency_s, app.jitter_s, app.burst_loss_probability,
            app.duplicate_probability) == (0.0,) * 5
    assert app.range_m == radio.range_m
    model = RadioModel(radio, seed=3)
    assert not model.delays
    assert all(model.lost(0, 1, (1, k, 0)) is None for k in range(200))
    same = RadioConfig(loss_probability=0.5)
    assert application_radio(same) is same


def test_scenario_radio_mode_is_validated():
    s = load_scenario("empty", overrides=["radio.mode=kernel", "radio.rate_kbit=500"])
    assert s.radio.mode == "kernel" and s.radio.rate_kbit == 500.0
    with pytest.raises(ConfigError, match=r"radio\.mode"):
        load_scenario("empty", overrides=["radio.mode=ether"])
    with pytest.raises(ConfigError, match=r"radio\.rate_kbit"):
        load_scenario("empty", overrides=["radio.rate_kbit=500"])


def test_launch_option_netns():
    opts = LaunchOptions(scenario="tower", netns=True)
    assert "--netns" in opts.to_argv()
    with pytest.raises(ConfigError, match="netns"):
        LaunchOptions(netns="yes")


def test_unavailable_names_the_reason(monkeypatch):
    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    assert "root" in netns.unavailable()
    monkeypatch.setattr(netns.os, "geteuid", lambda: 0)
    monkeypatch.setattr(netns.shutil, "which", lambda name: None if name == "tc" else "/x")
    monkeypatch.setattr(netns.sys, "platform", "linux")
    assert netns.unavailable() is None
    assert "'tc' command" in netns.unavailable(need_tc=True)
    monkeypatch.setattr(netns.sys, "platform", "darwin")
    assert "need Linux" in netns.unavailable()
