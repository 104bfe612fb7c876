"""The fleet's Envoy configuration, rendered from one template for every topology.

``render_envoy`` returns Envoy's v3 bootstrap as a dict (written as JSON, which Envoy reads like
YAML): two listeners (gRPC over cleartext HTTP/2, and HTTP/1.1) in front of two clusters of the
same replicas, one per protocol. Both clusters route by a ring hash of the episode header the SDK
sends on every call (``x-t2mem-episode-id``), so every call of an episode reaches one replica
while the ring is unchanged; a call without the header goes to any replica. Per cluster:

* active health checks: the gRPC health service (gRPC cluster), ``GET /readyz`` (HTTP cluster),
  every ``health_interval_s``; one failure takes a replica off the ring, one success puts it back;
* outlier ejection: consecutive gateway failures (connect failure, reset, 502/503/504) eject a
  replica for ``ejection_s`` even between health checks;
* retries: on connect failure, reset, refused stream and (gRPC) UNAVAILABLE / (HTTP) 503, up to
  ``retries`` times, each to a replica not tried yet (the ring's next one). Retrying any call is
  safe: every episode call carries its step and a repeat is answered from the replica's cache.

Envoy's admin interface (stats, ``/clusters``, and ``POST /quitquitquit``, which stops Envoy:
it has no authentication) listens on ``admin_host``, loopback by default, whatever host the
listeners bind.

``local``: the launcher's loopback topology (static addresses); ``dns``: compose and Kubernetes,
where each replica is a DNS name (``STRICT_DNS`` clusters).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

EPISODE_HEADER = "x-t2mem-episode-id"  # the same name as t2mem_client.transports.EPISODE_HEADER
_HCM = "type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager"
_ROUTER = "type.googleapis.com/envoy.extensions.filters.http.router.v3.Router"
_UPSTREAM_HTTP = "type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions"
_PREVIOUS_HOSTS = "type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate"


@dataclass(frozen=True)
class Replica:
    """One replica's addresses as Envoy reaches it (an IP or a DNS name)."""

    host: str
    grpc_port: int
    http_port: int


@dataclass(frozen=True)
class EnvoyConfig:
    """The balancer's knobs; the defaults suit a loopback fleet and a small cluster alike."""

    listen_host: str = "127.0.0.1"
    grpc_port: int = 50051
    http_port: int = 8000
    admin_port: int = 9901  # Envoy's own stats: GET /stats, /clusters
    # The admin interface has no authentication and can stop Envoy (POST /quitquitquit): it
    # listens on loopback whatever listen_host is (set another address only on a private network)
    admin_host: str = "127.0.0.1"
    health_interval_s: float = 0.5
    ejection_s: float = 5.0
    retries: int = 3
    route_timeout_s: float = 120.0
    ring_size: int = 1024
    dns: bool = False  # STRICT_DNS clusters (compose, Kubernetes) instead of static addresses
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("grpc_port", "http_port", "admin_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ValueError(f"{name}: expected a port in 0..65535, got {port}")
        if self.health_interval_s <= 0:
            raise ValueError(f"health_interval_s: expected > 0, got {self.health_interval_s}")
        if self.retries < 0:
            raise ValueError(f"retries: expected >= 0, got {self.retries}")


def _duration(seconds: float) -> str:
    return f"{seconds:.3f}s"


def _address(host: str, port: int) -> dict[str, Any]:
    return {"socket_address": {"address": host, "port_value": port}}


def _listener(name: str, cfg: EnvoyConfig, port: int, cluster: str, grpc: bool) -> dict[str, Any]:
    retry_on = "connect-failure,reset,refused-stream," + ("unavailable" if grpc else "retriable-status-codes")
    retry: dict[str, Any] = {
        "retry_on": retry_on,
        "num_retries": cfg.retries,
        "retry_host_predicate": [{"name": "envoy.retry_host_predicates.previous_hosts",
                                  "typed_config": {"@type": _PREVIOUS_HOSTS}}],
        "host_selection_retry_max_attempts": 5,
        "retry_back_off": {"base_interval": "0.05s", "max_interval": "0.5s"},
    }  # fmt: skip
    if not grpc:
        retry["retriable_status_codes"] = [503]
    route = {
        "cluster": cluster,
        "timeout": _duration(cfg.route_timeout_s),
        "hash_policy": [{"header": {"header_name": EPISODE_HEADER}}],
        "retry_policy": retry,
    }
    manager = {
        "@type": _HCM,
        "stat_prefix": name,
        "codec_type": "HTTP2" if grpc else "HTTP1",
        "route_config": {
            "name": f"{name}_routes",
            "virtual_hosts": [
                {"name": name, "domains": ["*"], "routes": [{"match": {"prefix": "/"}, "route": route}]}
            ],
        },
        "http_filters": [{"name": "envoy.filters.http.router", "typed_config": {"@type": _ROUTER}}],
    }
    if grpc:
        manager["http2_protocol_options"] = {"max_concurrent_streams": 1024}
    return {
        "name": name,
        "address": _address(cfg.listen_host, port),
        "filter_chains": [{"filters": [{"name": "envoy.filters.network.http_connection_manager",
                                        "typed_config": manager}]}],
    }  # fmt: skip


def _cluster(name: str, cfg: EnvoyConfig, replicas: Sequence[Replica], grpc: bool) -> dict[str, Any]:
    endpoints = [
        {"endpoint": {"address": _address(r.host, r.grpc_port if grpc else r.http_port)}} for r in replicas
    ]
    check: dict[str, Any] = {
        "timeout": _duration(max(0.2, cfg.health_interval_s)),
        "interval": _duration(cfg.health_interval_s),
        "no_traffic_interval": _duration(cfg.health_interval_s),
        "unhealthy_threshold": 1,
        "healthy_threshold": 1,
    }
    if grpc:
        check["grpc_health_check"] = {}
    else:
        check["http_health_check"] = {"path": "/readyz"}
    cluster: dict[str, Any] = {
        "name": name,
        "type": "STRICT_DNS" if cfg.dns else "STATIC",
        "connect_timeout": "0.5s",
        "lb_policy": "RING_HASH",
        "ring_hash_lb_config": {"minimum_ring_size": cfg.ring_size, "maximum_ring_size": cfg.ring_size * 8},
        "load_assignment": {"cluster_name": name, "endpoints": [{"lb_endpoints": endpoints}]},
        "health_checks": [check],
        "outlier_detection": {
            "consecutive_5xx": 5,
            "consecutive_gateway_failure": 2,
            "interval": "1s",
            "base_ejection_time": _duration(cfg.ejection_s),
            "max_ejection_percent": 100,
        },
        "common_lb_config": {"healthy_panic_threshold": {"value": 0.0}},  # never route to a dead replica
    }
    if grpc:
        cluster["typed_extension_protocol_options"] = {
            "envoy.extensions.upstreams.http.v3.HttpProtocolOptions": {
                "@type": _UPSTREAM_HTTP,
                "explicit_http_config": {"http2_protocol_options": {}},
            }
        }
    return cluster


def render_envoy(replicas: Sequence[Replica], cfg: EnvoyConfig = EnvoyConfig()) -> dict[str, Any]:
    """Envoy's bootstrap (a JSON-able dict) for ``replicas`` behind ``cfg``'s two listeners."""
    if not replicas:
        raise ValueError("replicas: expected at least one replica, got none")
    return {
        "admin": {"address": _address(cfg.admin_host, cfg.admin_port)},
        "static_resources": {
            "listeners": [
                _listener("t2mem_grpc", cfg, cfg.grpc_port, "replicas_grpc", grpc=True),
                _listener("t2mem_http", cfg, cfg.http_port, "replicas_http", grpc=False),
            ],
            "clusters": [
                _cluster("replicas_grpc", cfg, replicas, grpc=True),
                _cluster("replicas_http", cfg, replicas, grpc=False),
            ],
        },
        **cfg.extra,
    }


def write_envoy(path: Path, replicas: Sequence[Replica], cfg: EnvoyConfig = EnvoyConfig()) -> Path:
    """Render and write the config as JSON (sorted keys: the same inputs give the same bytes)."""
    path.write_text(json.dumps(render_envoy(replicas, cfg), indent=2, sort_keys=True) + "\n")
    return path
