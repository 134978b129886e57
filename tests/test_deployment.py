"""The deployment file (``runtime.deployment``): what it holds, and one-line errors naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from runtime.deployment import DEFAULT_LEASE_S, DEFAULT_PORT, DeploymentError, load_deployment, parse_deployment

GOOD = """
scenario = "fleet.toml"
seed = 4
duration_s = 2.5

[[hosts]]
name = "a"
address = "10.213.7.1"
robots = [2, 0, 1]
coordinator = true

[[hosts]]
name = "b-2"
address = "fd00::2"
robots = [3, 4]
port = 7500
"""


def test_a_deployment_names_hosts_addresses_robots_and_who_connects_to_whom(tmp_path: Path) -> None:
    (tmp_path / "fleet.toml").write_text("")
    (tmp_path / "deploy.toml").write_text(GOOD)
    d = load_deployment(tmp_path / "deploy.toml")
    assert d.scenario == tmp_path / "fleet.toml" and d.seed == 4 and d.duration_s == 2.5
    assert d.lease_s == DEFAULT_LEASE_S == 2.0
    assert parse_deployment(GOOD.replace("seed = 4", "lease_s = 5")).lease_s == 5.0
    a, b = d.hosts
    assert (a.name, a.address, a.robots, a.port, a.coordinator) == ("a", "10.213.7.1", (0, 1, 2), DEFAULT_PORT, True)
    assert (b.name, b.robots, b.port, b.coordinator, b.endpoint) == ("b-2", (3, 4), 7500, False, "tcp/[fd00::2]:7500")
    assert d.coordinator is a and d.host("b-2") is b and d.host_of(4) is b
    assert d.connects_to("a") == () and d.connects_to("b-2") == (a,)
    d.check_robots(5)
    with pytest.raises(DeploymentError, match=r"robot 5 of the scenario is on no host"):
        d.check_robots(6)
    with pytest.raises(DeploymentError, match=r"'hosts\[1\].robots' names robot 4, but the scenario has robots 0..3"):
        d.check_robots(4)
    with pytest.raises(DeploymentError, match=r"--name 'c': no such host in the deployment \(hosts: a, b-2\)"):
        d.host("c")


@pytest.mark.parametrize(("change", "message"), [
    (("robots = [3, 4]", "robots = [3, 1]"), r"'hosts\[1\].robots': robot 1 is also on hosts\[0\]"),
    (("robots = [3, 4]", "robots = []"), r"'hosts\[1\].robots' must be a non-empty list of robot indices"),
    (("robots = [3, 4]", "robots = [3, 3]"), r"'hosts\[1\].robots' lists a robot twice"),
    (("robots = [3, 4]", "robots = [3, true]"), r"'hosts\[1\].robots' must be a non-empty list"),
    (('name = "b-2"', 'name = "a"'), r"'hosts\[1\].name': 'a' is also hosts\[0\]'s name"),
    (('name = "b-2"', 'name = "b 2"'), r"'hosts\[1\].name' must be 1..32 characters"),
    (('address = "fd00::2"', 'address = "robot.lan"'), r"'hosts\[1\].address' must be an IPv4 or IPv6 address"),
    (('address = "fd00::2"', 'address = "224.0.0.1"'), r"'hosts\[1\].address' must be one host's own address, "
                                                       r"not a multicast"),
    (('address = "fd00::2"', 'address = "0.0.0.0"'), r"not the unspecified address"),
    (('address = "fd00::2"\nrobots = [3, 4]\nport = 7500', 'address = "10.213.7.1"\nrobots = [3, 4]\nport = 7447'),
     r"'hosts\[1\].address': tcp/10.213.7.1:7447 is also hosts\[0\]'s router"),
    (("port = 7500", "port = 0"), r"'hosts\[1\].port' must be a TCP port, an integer in \[1, 65535\]; got 0"),
    (("port = 7500", "colour = 1"), r"unknown deployment key 'hosts\[1\].colour' \(known: name, address"),
    (("coordinator = true", "coordinator = false"), r"'hosts\[\*\].coordinator' must be true on exactly one "
                                                   r"host; it is on none"),
    (("port = 7500", "coordinator = true"), r"it is on hosts \[0, 1\]"),
    (("coordinator = true", 'coordinator = "yes"'), r"'hosts\[0\].coordinator' must be true or false"),
    (("seed = 4", "seed = -1"), r"'seed' must be an integer in \[0, 2\^63\)"),
    (("duration_s = 2.5", "duration_s = 0.01"), r"'duration_s' must be in \[0.1, 3600\] s"),
    (("seed = 4", "lease_s = 0.2"), r"'lease_s' must be in \[0.5, 60\] s; got 0.2"),
    (("seed = 4", 'lease_s = "2"'), r"'lease_s' must be in \[0.5, 60\] s; got '2'"),
    (("seed = 4", "sede = 4"), r"unknown deployment key 'sede' \(known: scenario, seed"),
    (('name = "a"', 'nme = "a"'), r"unknown deployment key 'hosts\[0\].nme'"),
    (('address = "10.213.7.1"\n', ""), r"missing deployment key 'hosts\[0\].address'"),
    (("duration_s = 2.5", "duration_s = [2"), r"deploy: not valid TOML"),
])
def test_a_bad_deployment_is_one_line_naming_the_key(change: tuple[str, str], message: str) -> None:
    text = GOOD.replace(*change, 1)
    assert text != GOOD
    with pytest.raises(DeploymentError, match=message) as caught:
        parse_deployment(text, "deploy")
    assert "\n" not in str(caught.value)


def test_no_hosts_and_an_unreadable_file_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DeploymentError, match=r"'hosts' must be a non-empty list of \[\[hosts\]\] tables"):
        parse_deployment("seed = 1\n")
    with pytest.raises(DeploymentError, match=r"cannot read deployment file .*nope.toml"):
        load_deployment(tmp_path / "nope.toml")


def test_doctests_of_the_fleet_modules() -> None:
    import doctest

    import hil.host
    import protocols.fleet
    import runtime.deployment
    import runtime.truth_csv

    for module in (runtime.deployment, protocols.fleet, hil.host, runtime.truth_csv):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__
