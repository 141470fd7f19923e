"""Where the per-frame and per-drive work runs: the `--cluster` value, parsed once for every command.

    (nothing)          in this process, one task after the other (the default: no cluster to start)
    local:N            a Dask LocalCluster of N single-threaded worker processes on this machine
    tcp://HOST:PORT    a running Dask scheduler (`dask scheduler`), its workers on any machine
    tls://HOST:PORT    the same over TLS (the security settings come from Dask's own config)

`$RADARLABEL_CLUSTER` supplies the value when the option is not given. `--workers N` of `build`
and `autolabel` is an alias: 1 is in this process, N >= 2 is `local:N`. A bad value raises
ValueError with one line that names it and lists the accepted forms.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass

__all__ = ["ClusterSpec", "parse_cluster", "cluster_from_options", "CLUSTER_ENV", "FORMS"]

CLUSTER_ENV = "RADARLABEL_CLUSTER"
FORMS = "local:N (N worker processes on this machine), tcp://HOST:PORT or tls://HOST:PORT (a Dask scheduler)"
_LOCAL = re.compile(r"local:(\d+)")
_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-_]+):(\d{1,5})")
MAX_LOCAL_WORKERS = 256


@dataclass(frozen=True)
class ClusterSpec:
    """kind 'in-process', 'local' (n_workers processes) or 'scheduler' (address); `source` says
    where the value came from (for messages)."""

    kind: str
    n_workers: int = 1
    address: str | None = None
    source: str = "default"

    @property
    def label(self) -> str:
        if self.kind == "in-process":
            return "in this process"
        if self.kind == "local":
            return f"Dask local:{self.n_workers}"
        return f"Dask scheduler {self.address}"


def parse_cluster(value: str | None, source: str = "--cluster") -> ClusterSpec:
    """The spec of one `--cluster` value; None or '' is in this process."""
    if value is None or not value.strip():
        return ClusterSpec("in-process", source=source)
    v = value.strip()
    m = _LOCAL.fullmatch(v)
    if m:
        n = int(m.group(1))
        if not 1 <= n <= MAX_LOCAL_WORKERS:
            raise ValueError(f"{source} {v!r}: local needs 1 to {MAX_LOCAL_WORKERS} workers")
        return ClusterSpec("local", n, source=source)
    m = _ADDRESS.fullmatch(v)
    if m:
        port = int(m.group(3))
        if not 1 <= port <= 65535:
            raise ValueError(f"{source} {v!r}: port {port} is not in 1..65535")
        return ClusterSpec("scheduler", address=v, source=source)
    hint = " (give the scheme: tcp://HOST:PORT)" if re.fullmatch(r"[A-Za-z0-9.\-_]+:\d+", v) else ""
    raise ValueError(f"{source} {v!r} is not a cluster{hint}; expected {FORMS}")


def cluster_from_options(cluster: str | None, workers: int | None = None) -> ClusterSpec:
    """The spec a command runs on: --cluster, else --workers, else $RADARLABEL_CLUSTER, else in
    this process. Both options at once is an error (they would disagree)."""
    if cluster is not None and workers is not None:
        raise ValueError("give --cluster or --workers, not both (--workers N is --cluster local:N)")
    if cluster is not None:
        return parse_cluster(cluster, "--cluster")
    if workers is not None:
        if workers < 1:
            raise ValueError(f"--workers must be at least 1, got {workers}")
        return ClusterSpec("in-process", source="--workers") if workers == 1 else \
            ClusterSpec("local", int(workers), source="--workers")
    env = os.environ.get(CLUSTER_ENV)
    if env is not None and env.strip():
        return parse_cluster(env, f"${CLUSTER_ENV}")
    return ClusterSpec("in-process")
