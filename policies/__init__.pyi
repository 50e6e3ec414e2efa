# policies' exports, written once: type checkers, IDEs and the API reference read this stub,
# and policies/__init__.py imports each name from here on first use (mat.shared.lazy).
from policies.config import MatConfig as MatConfig
from policies.config import PolicyConfig as PolicyConfig
from policies.config import QuestionerConfig as QuestionerConfig
from policies.config import TrainConfig as TrainConfig
from policies.data import Demo as Demo
from policies.data import Vocab as Vocab
from policies.data import qa_statement as qa_statement
from policies.hookspecs import hookimpl as hookimpl
from policies.maper import MAPer as MAPer
from policies.online import EpisodeRecord as EpisodeRecord
from policies.online import run_episodes as run_episodes
from policies.policy import Performer as Performer
from policies.policy import PolicySpec as PolicySpec
from policies.questioner import AskAll as AskAll
from policies.questioner import AskAppearance as AskAppearance
from policies.questioner import LearnedQuestioner as LearnedQuestioner
from policies.questioner import NeverAsk as NeverAsk
from policies.questioner import QuestionerNet as QuestionerNet
from policies.robust import DemoRobustness as DemoRobustness
from policies.robust import demo_robustness as demo_robustness
from policies.robust import robustness as robustness
from policies.robust import site_sets as site_sets
from policies.train import train_performer as train_performer
from policies.variants import make_config as make_config
from policies.variants import variant_info as variant_info
from policies.variants import variant_infos as variant_infos
