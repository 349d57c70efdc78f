"""Past one machine: database URLs (Optuna's RDB storage, the MLflow server's store) and
``clfnet server``, the MLflow tracking server that ``make server`` starts.

The server keeps runs in a database (SQLite by default, PostgreSQL when ``$CLFNET_DB_URL`` or
``--store`` names one) and proxies artifacts into a local folder, so clients need no access to
that folder: they upload and download through the server. It binds to 127.0.0.1 unless told
otherwise; MLflow has no login, so whoever reaches the port can read and write every run.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
from pathlib import Path

DEFAULT_STORE = "runs/server/mlflow.db"
DEFAULT_ARTIFACTS = "runs/server/artifacts"
DEFAULT_PORT = 5001  # make ui takes 5000


def shown(url: str) -> str:
    """``url`` with its password hidden, for messages and reports."""
    if "://" not in url:
        return url
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def database_error(url: str, err: BaseException, what: str) -> ValueError:
    """One line for a database ``what`` that cannot be opened: no driver, a bad URL, or the server's
    own reason (it does not answer, the password is wrong, the database does not exist)."""
    import sqlalchemy.exc

    if isinstance(err, ImportError):  # Optuna re-raises the driver's ModuleNotFoundError as one
        driver = getattr(err, "name", None) or getattr(err.__cause__, "name", None) or "of its database"
        extra = " (pip install 'clfnet[postgres]')" if url.startswith("postgresql") else ""
        return ValueError(f"{what} {shown(url)} needs the driver {driver}{extra}")
    if isinstance(err, sqlalchemy.exc.ArgumentError):
        return ValueError(f"{what}: not a database URL: {shown(url)} ({err})")
    reason = str(getattr(err, "orig", None) or err).strip().splitlines()[0]
    return ValueError(f"cannot open {what} {shown(url)}: {reason}")


def engine_options(url: str) -> dict:
    """A PostgreSQL host that drops packets fails in 10 s, not after the kernel's minutes of retries;
    a pooled connection that a server restart closed is tested and replaced before it is used."""
    if url.startswith("postgresql"):
        return {"connect_args": {"connect_timeout": 10}, "pool_pre_ping": True}
    return {}


def check_database(url: str, what: str = "the database") -> None:
    """Connect once to ``url``, or raise :func:`database_error`'s one line."""
    import sqlalchemy

    try:
        engine = sqlalchemy.create_engine(url, **engine_options(url))
        with engine.connect():
            pass
        engine.dispose()
    except (ImportError, sqlalchemy.exc.SQLAlchemyError) as err:
        raise database_error(url, err, what) from None


def loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


def allowed_hosts(names: list[str]) -> str:
    """The Host headers the server accepts: MLflow's defaults (localhost and private addresses,
    against DNS rebinding) plus this machine's name and ``names``, with any port. Without them a
    client that names the server by host name (``http://trackhost:5001``) is refused."""
    from mlflow.server.security_utils import get_default_allowed_hosts

    names = [socket.gethostname(), socket.getfqdn(), *names]
    return ",".join(dict.fromkeys([*get_default_allowed_hosts(), *names, *(f"{n}:*" for n in names)]))


GRACEFUL_SHUTDOWN_S = 10  # seconds a stopping server gives its open requests


def server_command(
    store: str, artifacts: str, host: str, port: int, workers: int, names: list[str] = ()
) -> list[str]:
    """``mlflow server`` over ``store`` with artifacts proxied into the folder ``artifacts``."""
    mlflow = shutil.which("mlflow", path=os.path.dirname(sys.executable)) or "mlflow"
    return [
        mlflow,
        "server",
        "--backend-store-uri",
        store,
        "--artifacts-destination",
        str(Path(artifacts).resolve()),
        "--serve-artifacts",
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
        "--allowed-hosts",
        allowed_hosts(list(names)),
        # A client that holds a connection open cannot keep a stopped server up: uvicorn waits
        # for its connections without end unless told how long.
        "--uvicorn-opts",
        f"--timeout-graceful-shutdown {GRACEFUL_SHUTDOWN_S}",
    ]


def serve(
    store: str | None, artifacts: str, host: str, port: int, workers: int, names: list[str] = ()
) -> None:
    """Check the store and the port, say where the server is, then become ``mlflow server``."""
    store = store or os.environ.get("CLFNET_DB_URL") or f"sqlite:///{Path(DEFAULT_STORE).resolve()}"
    if "://" not in store:
        raise ValueError(f"--store must be a database URL (sqlite:///PATH, postgresql://...), got {store!r}")
    if store.startswith("sqlite:///"):
        Path(store[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
    check_database(store, "the tracking store")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        # As the server will: a port whose last connections are in TIME_WAIT is free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as err:
            raise ValueError(
                f"cannot listen on {host}:{port} ({err.strerror}): another server? --port"
            ) from None
    Path(artifacts).mkdir(parents=True, exist_ok=True)
    uri = f"http://{socket.gethostname() if host in ('0.0.0.0', '::') else host}:{port}"
    reach = (
        f"bound to {host}: this machine only (--host 0.0.0.0 to serve others)"
        if loopback(host)
        else f"bound to {host}: other machines reach it, and MLflow has no login"
    )
    print(f"MLflow tracking server: store {shown(store)}, artifacts {artifacts}; {reach}")
    print(f"export MLFLOW_TRACKING_URI={uri}", flush=True)
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # its job runner: ~2 GB unused
    command = server_command(store, artifacts, host, port, workers, names)
    os.execvpe(command[0], command, env)
