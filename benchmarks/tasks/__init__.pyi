# benchmarks.tasks' exports, written once: type checkers, IDEs and the API reference read this
# stub, and benchmarks/tasks/__init__.py imports each name from here on first use
# (mat.shared.lazy).
from benchmarks.tasks.base import StepResult as StepResult
from benchmarks.tasks.base import SubgoalEnv as SubgoalEnv
from benchmarks.tasks.base import Task as Task
from benchmarks.tasks.base import TaskUnsupportedError as TaskUnsupportedError
from benchmarks.tasks.base import VectorEnv as VectorEnv
from benchmarks.tasks.dataset import SPLITS as SPLITS
from benchmarks.tasks.dataset import LoadResult as LoadResult
from benchmarks.tasks.dataset import UnknownSplitError as UnknownSplitError
from benchmarks.tasks.dataset import load_split as load_split
from benchmarks.tasks.episodes import QUESTION_TYPES as QUESTION_TYPES
from benchmarks.tasks.episodes import Answer as Answer
from benchmarks.tasks.episodes import LowAction as LowAction
from benchmarks.tasks.episodes import Subgoal as Subgoal
from benchmarks.tasks.episodes import SubgoalEpisode as SubgoalEpisode
from benchmarks.tasks.episodes import Trajectory as Trajectory
from benchmarks.tasks.hookspecs import hookimpl as hookimpl
from benchmarks.tasks.registry import TaskInfo as TaskInfo
from benchmarks.tasks.registry import TaskRegistrationError as TaskRegistrationError
from benchmarks.tasks.registry import UnknownTaskError as UnknownTaskError
from benchmarks.tasks.registry import create_task as create_task
from benchmarks.tasks.registry import task_infos as task_infos
from benchmarks.tasks.traj import TrajFormatError as TrajFormatError
from benchmarks.tasks.traj import parse_trajectory as parse_trajectory
from benchmarks.tasks.traj import read_trajectory as read_trajectory
