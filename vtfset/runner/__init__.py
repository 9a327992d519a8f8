"""Running stages: items, fingerprints, records, executors. Stages themselves live in vtfset/stages/."""

from .executor import Executor, Interrupted
from .local import LocalExecutor, cores, default_workers
from .stats import last_run_stats
from .plan import Planner
from .run import RunRefused, pipeline_status, run_stages, stages_until
from .view import WorkspaceView
from .stage import (DATASET, DIR, EMPTY, FACT, FACTS, Budget, ConfigView, File, Item, ItemError, Listed, PerClip, PerGroup, PerVideo,
                    Resources, Result, Ship, Stage, StageRefused)

__all__ = ["DATASET", "DIR", "EMPTY", "FACT", "FACTS", "Budget", "ConfigView", "Executor", "File", "Interrupted", "Item", "ItemError", "Listed", "LocalExecutor",
           "PerClip", "PerGroup", "PerVideo", "Planner", "Resources", "Result", "RunRefused", "Ship", "Stage", "StageRefused",
           "cores", "default_workers", "last_run_stats", "pipeline_status", "run_stages", "stages_until",
           "WorkspaceView"]
