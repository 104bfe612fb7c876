"""The fleet's Envoy config: rendered from ``t2mem_server.envoy_config`` and validated by Envoy itself."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from t2mem_client.transports import EPISODE_HEADER
from t2mem_server.envoy_config import EnvoyConfig, Replica, render_envoy, write_envoy
from t2mem_server.fleet import envoy_binary

REPLICAS = [Replica("127.0.0.1", 50061 + i, 8061 + i) for i in range(3)]


def validate(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [envoy_binary(), "--mode", "validate", "-c", str(path), "--disable-hot-restart"],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("dns", [False, True], ids=["static", "dns"])
def test_envoy_accepts_the_rendered_config(tmp_path: Path, dns: bool) -> None:
    replicas = [Replica(f"replica-{i}.t2mem", 50051, 8000) for i in range(3)] if dns else REPLICAS
    path = write_envoy(tmp_path / "envoy.json", replicas, EnvoyConfig(dns=dns))
    result = validate(path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "OK" in result.stdout + result.stderr


def test_envoy_refuses_a_broken_config(tmp_path: Path) -> None:
    """The validation is real: a cluster with an unknown load-balancing policy is refused."""
    config = render_envoy(REPLICAS)
    config["static_resources"]["clusters"][0]["lb_policy"] = "NO_SUCH_POLICY"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(config))
    assert validate(path).returncode != 0


def test_routes_hash_the_episode_header_with_health_checks_ejection_and_retries() -> None:
    config = render_envoy(REPLICAS, EnvoyConfig(grpc_port=7001, http_port=7002))
    listeners = {x["name"]: x for x in config["static_resources"]["listeners"]}
    clusters = {c["name"]: c for c in config["static_resources"]["clusters"]}
    assert listeners["t2mem_grpc"]["address"]["socket_address"]["port_value"] == 7001
    assert listeners["t2mem_http"]["address"]["socket_address"]["port_value"] == 7002
    for name, grpc in (("t2mem_grpc", True), ("t2mem_http", False)):
        manager = listeners[name]["filter_chains"][0]["filters"][0]["typed_config"]
        assert manager["codec_type"] == ("HTTP2" if grpc else "HTTP1")
        route = manager["route_config"]["virtual_hosts"][0]["routes"][0]["route"]
        assert route["hash_policy"] == [{"header": {"header_name": EPISODE_HEADER}}]
        retry_on = set(route["retry_policy"]["retry_on"].split(","))
        assert {"connect-failure", "reset"} <= retry_on
        assert (
            ("unavailable" in retry_on)
            if grpc
            else (route["retry_policy"]["retriable_status_codes"] == [503])
        )
    for name, grpc in (("replicas_grpc", True), ("replicas_http", False)):
        cluster = clusters[name]
        assert cluster["lb_policy"] == "RING_HASH"
        check = cluster["health_checks"][0]
        assert ("grpc_health_check" in check) if grpc else (check["http_health_check"]["path"] == "/readyz")
        assert cluster["outlier_detection"]["consecutive_gateway_failure"] >= 1
        ports = [e["endpoint"]["address"]["socket_address"]["port_value"] for e in
                 cluster["load_assignment"]["endpoints"][0]["lb_endpoints"]]  # fmt: skip
        assert ports == [r.grpc_port if grpc else r.http_port for r in REPLICAS]


def test_bad_input_names_the_field() -> None:
    with pytest.raises(ValueError, match="replicas: expected at least one"):
        render_envoy([])
    with pytest.raises(ValueError, match="grpc_port: expected a port"):
        EnvoyConfig(grpc_port=70000)
    with pytest.raises(ValueError, match="health_interval_s"):
        EnvoyConfig(health_interval_s=0)


def test_the_admin_interface_listens_on_loopback_whatever_the_listeners_host() -> None:
    """Envoy's admin has no authentication and POST /quitquitquit stops it: never on 0.0.0.0."""
    from t2mem_server.fleet import Fleet

    config = render_envoy(REPLICAS, EnvoyConfig(listen_host="0.0.0.0"))
    assert config["admin"]["address"]["socket_address"]["address"] == "127.0.0.1"
    listeners = config["static_resources"]["listeners"]
    assert {x["address"]["socket_address"]["address"] for x in listeners} == {"0.0.0.0"}
    fleet = Fleet(1, host="0.0.0.0", admin_port=9911)  # what t2mem-fleet --host 0.0.0.0 renders
    assert fleet.envoy_config().admin_host == "127.0.0.1" and fleet.envoy_config().listen_host == "0.0.0.0"
    assert fleet.describe()["admin"] == {"host": "127.0.0.1", "port": 9911}
