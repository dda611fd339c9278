"""SQLAlchemy models shared by the API, the workers and the admin commands.

Each resource lives in its own module; importing this package registers all of them on
``Base.metadata`` (Alembic's autogenerate and the tests rely on that).
"""

from service.models.base import Base
from service.models.clients import ApiClient
from service.models.evaluations import Evaluation, EvaluationScene
from service.models.gallery import GallerySnapshot, GalleryTile
from service.models.jobs import Job, JobEvent, JobInput, JobRender, JobResult

__all__ = [
    "ApiClient",
    "Base",
    "Evaluation",
    "EvaluationScene",
    "GallerySnapshot",
    "GalleryTile",
    "Job",
    "JobEvent",
    "JobInput",
    "JobRender",
    "JobResult",
]
