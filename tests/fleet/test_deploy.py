"""``deploy/``: rendered from the fleet's one Envoy template, validated by Envoy, consistent."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from t2mem_server import deploy
from t2mem_server.fleet import envoy_binary

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def envoy_validate(path: Path) -> None:
    result = subprocess.run(
        [envoy_binary(), "--mode", "validate", "-c", str(path), "--disable-hot-restart"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def endpoints(envoy: dict, cluster: str) -> list[tuple[str, int]]:
    (found,) = [c for c in envoy["static_resources"]["clusters"] if c["name"] == cluster]
    addresses = [
        e["endpoint"]["address"]["socket_address"]
        for e in found["load_assignment"]["endpoints"][0]["lb_endpoints"]
    ]
    return [(a["address"], a["port_value"]) for a in addresses]


def test_the_committed_files_are_the_rendered_ones() -> None:
    rendered = deploy.render(3)
    committed = sorted(p.relative_to(DEPLOY).as_posix() for p in DEPLOY.rglob("*.json"))
    assert committed == sorted(rendered)
    for name, doc in rendered.items():
        assert (DEPLOY / name).read_text() == deploy.text(doc), (
            f"deploy/{name}: run python -m t2mem_server.deploy deploy"
        )


def test_envoy_accepts_every_rendered_envoy_config(tmp_path: Path) -> None:
    envoy_validate(DEPLOY / "envoy.json")
    envoy_validate(DEPLOY / "envoy-compose.json")
    (config_map,) = [
        x
        for x in json.loads((DEPLOY / "kubernetes/envoy.json").read_text())["items"]
        if x["kind"] == "ConfigMap"
    ]
    path = tmp_path / "configmap-envoy.json"
    path.write_text(config_map["data"]["envoy.json"])
    envoy_validate(path)
    assert json.loads(path.read_text()) == json.loads((DEPLOY / "envoy.json").read_text())


def test_compose_and_kubernetes_name_the_replicas_envoy_routes_to() -> None:
    files = deploy.render(4)
    compose = files["compose.json"]["services"]
    hosts = endpoints(files["envoy-compose.json"], "replicas_grpc")
    assert hosts == [(f"replica-{i}", deploy.GRPC_PORT) for i in range(4)]
    for host, _ in hosts:
        args = compose[host]["command"]
        assert (
            args[args.index("--store") + 1] == deploy.STORE_URL
            and args[args.index("--replica-id") + 1] == host
        )
    assert "t2mem-store" in compose and deploy.STORE_URL.startswith("redis://t2mem-store:")

    items = {(x["kind"], x["metadata"]["name"]): x for f in ("store.json", "replicas.json", "envoy.json")
             for x in files[f"kubernetes/{f}"]["items"]}  # fmt: skip
    sts = items[("StatefulSet", "t2mem-replica")]["spec"]
    headless = items[("Service", sts["serviceName"])]["spec"]
    assert headless["clusterIP"] == "None" and sts["replicas"] == 4
    assert headless["selector"] == sts["template"]["metadata"]["labels"]
    k8s_hosts = endpoints(files["envoy.json"], "replicas_http")
    assert k8s_hosts == [(f"t2mem-replica-{i}.{sts['serviceName']}", deploy.HTTP_PORT) for i in range(4)]
    container = sts["template"]["spec"]["containers"][0]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["args"][container["args"].index("--store") + 1] == deploy.STORE_URL
    store_port = items[("Service", "t2mem-store")]["spec"]["ports"][0]["port"]
    assert deploy.STORE_URL.endswith(f":{store_port}/0")
    front = items[("Service", "t2mem")]["spec"]
    assert front["selector"] == items[("Deployment", "t2mem-envoy")]["spec"]["template"]["metadata"]["labels"]


def test_bad_replica_count_names_the_field() -> None:
    with pytest.raises(ValueError, match="replicas: expected >= 1"):
        deploy.render(0)
