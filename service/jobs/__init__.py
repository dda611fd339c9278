"""The jobs layer: the Celery app, its tasks and the runner that wires pipeline stages
(:mod:`worker`) to the database (:mod:`service.crud`).

Importing this package loads nothing (names only): the API sends tasks by these names and
never loads the runner or the stages. Submodules:

* :mod:`service.jobs.celery_app`  the app (the API builds it only to send);
* :mod:`service.jobs.tasks`       one line per task into :mod:`service.jobs.runner`;
* :mod:`service.jobs.runner`      one job or evaluation scene, start to finish, state in SQL;
* :mod:`service.jobs.reaper`      work whose worker stopped beating, released and re-sent;
* :mod:`service.jobs.threads`     the host's cores shared among its worker processes;
* :mod:`service.jobs.job_logging` every log line of a task names its job;
* :mod:`service.jobs.sync`        job inputs and gallery snapshots fetched from SQL;
* :mod:`service.jobs.gallery`     the gallery opened with its tile rows in SQL.
"""

from __future__ import annotations

DEFAULT_QUEUE = "geoloc"
# Splat training is CPU-bound and uses every core: one job per worker process; scale out with
# more workers instead.
WORKER_CONCURRENCY = 1

# Task names: the tasks register under them and the API and the reaper send by them.
TASK_LOCALIZE = "geoloc.localize"
TASK_INDEX_GALLERY = "geoloc.index_gallery"
TASK_REMOVE_TILES = "geoloc.remove_tiles"
TASK_PLAN_EVALUATION = "geoloc.plan_evaluation"
TASK_EVALUATE_SCENE = "geoloc.evaluate_scene"

# What each task's first argument names, for the log prefix of its lines.
TASK_SUBJECT = {
    TASK_LOCALIZE: "job", TASK_INDEX_GALLERY: "job", TASK_REMOVE_TILES: "job",
    TASK_PLAN_EVALUATION: "evaluation", TASK_EVALUATE_SCENE: "scene",
}
