"""The migrations make exactly the schema the models declare: Alembic's autogenerate
comparison of the migrated database against ``Base.metadata`` finds nothing to change (a
column, type, nullability, index or constraint that drifted fails here)."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import Column, Integer, MetaData, Table

from service.db import get_engine, upgrade_database
from service.models import Base


def _drift(url: str, metadata: MetaData = Base.metadata) -> list:
    with get_engine(url).connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        return compare_metadata(ctx, metadata)


def test_upgrade_head_on_sqlite_matches_models(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.sqlite3'}"
    upgrade_database(url)
    upgrade_database(url)  # idempotent
    assert _drift(url) == []


def test_upgrade_head_on_postgresql(pg_url: str) -> None:
    upgrade_database(pg_url)
    assert _drift(pg_url) == []


def test_the_comparison_sees_a_column_the_migrations_lack(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.sqlite3'}"
    upgrade_database(url)
    extra = MetaData()
    for table in Base.metadata.tables.values():
        table.to_metadata(extra)
    jobs = extra.tables["jobs"]
    Table("jobs", extra, Column("not_migrated", Integer), extend_existing=True)
    assert "not_migrated" in jobs.c
    drift = _drift(url, extra)
    assert [d[0] for d in drift] == ["add_column"] and drift[0][3].name == "not_migrated"


def _migrate_in_processes(url: str, n: int = 4) -> list[int]:
    """``n`` processes (as the API and workers started together) migrating one database."""
    import subprocess
    import sys

    code = "import sys; from service.db import upgrade_database; upgrade_database(sys.argv[1])"
    procs = [subprocess.Popen([sys.executable, "-c", code, url], stderr=subprocess.PIPE)
             for _ in range(n)]
    codes = []
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err.decode()[-2000:]
        codes.append(p.returncode)
    return codes


def test_processes_started_together_migrate_a_fresh_sqlite_file_once(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'fresh.sqlite3'}"
    assert _migrate_in_processes(url) == [0, 0, 0, 0]
    assert _drift(url) == []


def test_processes_started_together_migrate_a_fresh_postgresql_database_once(
    fresh_pg_url: str,
) -> None:
    assert _migrate_in_processes(fresh_pg_url) == [0, 0, 0, 0]
    assert _drift(fresh_pg_url) == []


def _scene_row_from_0005(url: str) -> None:
    """Migrate to 0005 (before per-iteration ranks) and store a finished scene there, with
    the columns that revision has: what a deployed database holds when 0006 arrives."""
    from sqlalchemy import text

    upgrade_database(url, "0005")
    with get_engine(url).begin() as conn:
        conn.execute(text(
            "INSERT INTO evaluations (id, key, dataset_path, layout, options, state, created_at) "
            "VALUES ('e' || :z, :z, '/d', 'sues200', '{}', 'running', CURRENT_TIMESTAMP)"),
            {"z": "0" * 31})
        conn.execute(text(
            "INSERT INTO evaluation_scenes (evaluation_id, scene_id, images_dir, true_tile_id, "
            "truth, state, attempts, rank, ap, finished_at) VALUES ('e' || :z, 's1', '/d', "
            "'t1', '{}', 'succeeded', 1, 1, 1.0, CURRENT_TIMESTAMP)"), {"z": "0" * 31})


def _old_scene_reads_as_unknown(url: str) -> None:
    from service.api.evaluation_summary import summarize
    from service.crud.evaluations import get_evaluation
    from service.db import session_scope

    upgrade_database(url)
    assert _drift(url) == []
    with session_scope(url) as s:
        ev = get_evaluation(session=s, evaluation_id="e" + "0" * 31, with_scenes=True)
        assert ev is not None
        (sc,) = ev.scenes
        assert sc.rank == 1 and sc.iteration_ranks is None and sc.started_at is None
        summary = summarize(ev)
    assert summary["r1_per_iteration"] == {"scenes": 0, "unknown": 1, "values": [],
                                           "final": None}
    assert summary["metrics"]["R@1"] == 100.0 and summary["eta"]["timed_scenes"] == 0


def test_0006_keeps_old_scene_rows_on_sqlite(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.sqlite3'}"
    _scene_row_from_0005(url)
    _old_scene_reads_as_unknown(url)


def test_0006_keeps_old_scene_rows_on_postgresql(fresh_pg_url: str) -> None:
    _scene_row_from_0005(fresh_pg_url)
    _old_scene_reads_as_unknown(fresh_pg_url)
