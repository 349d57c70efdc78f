"""New MLflow SQLite stores for the tests, copied from one migrated once per session.

MLflow makes a new SQLite store by running every Alembic migration since its first schema, about
2 s per store on these cores, and nearly every test that trains or evaluates makes one in its own
``tmp_path``. :func:`install` makes MLflow's table initialisation copy an empty store that was
migrated by MLflow itself the first time (SQLite's online backup, a page-for-page copy), so each
store is byte-for-byte what the migrations make. The tests of real processes (``python -m
clfnet``) still migrate their stores the way a user's first run does.

Installed by ``tests/conftest.py`` in the test process and by ``tests/cli.py``'s forkserver for
the commands it forks: ``CLFNET_TEST_MLFLOW_TEMPLATE`` names the template's path, and ``off``
lets every store migrate (to time the difference, or to rule the copy out of a failure).
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

ENV = "CLFNET_TEST_MLFLOW_TEMPLATE"


def install() -> None:
    import mlflow.store.db.utils as db_utils
    import mlflow.store.model_registry.sqlalchemy_store as registry_store

    migrate = db_utils._initialize_tables
    if getattr(migrate, "from_template", False) or os.environ.get(ENV) == "off":
        return

    def initialize(engine) -> None:
        template = Path(os.environ[ENV])
        target = engine.url.database if engine.url.get_backend_name() == "sqlite" else None
        if not target or target == ":memory:":
            return migrate(engine)
        if not template.is_file():  # the first store of the session: migrated by MLflow itself
            template.parent.mkdir(parents=True, exist_ok=True)
            partial = template.with_name(f"{template.name}.{os.getpid()}")
            migrate(engine)
            with sqlite3.connect(target) as source, sqlite3.connect(partial) as copy:
                source.backup(copy)
            os.replace(partial, template)
            return
        engine.dispose()  # nothing of the empty file is kept open while it is overwritten
        with sqlite3.connect(template) as source, sqlite3.connect(target) as copy:
            source.backup(copy)

    initialize.from_template = True
    db_utils._initialize_tables = initialize
    registry_store._initialize_tables = initialize


if os.environ.get(ENV):
    install()
