"""SQLAlchemy models shared by the API, the workers and the admin commands.

Each resource lives in its own module; importing this package registers all of them on
``Base.metadata`` (Alembic's autogenerate and the tests rely on that).
"""

from service.models.base import Base
from service.models.clients import ApiClient
from service.models.evaluations import Evaluation, EvaluationScene
from service.models.gallery import GalleryTile
from service.models.jobs import Job, JobEvent, JobRender, JobResult

__all__ = [
    "ApiClient",
    "Base",
    "Evaluation",
    "EvaluationScene",
    "GalleryTile",
    "Job",
    "JobEvent",
    "JobRender",
    "JobResult",
]
