# encoders' exports, written once: type checkers, IDEs and the API reference read this stub,
# and encoders/__init__.py imports each name from here on first use (mat.shared.lazy).
from encoders.base import MODALITIES as MODALITIES
from encoders.base import Encoder as Encoder
from encoders.base import Features as Features
from encoders.create import DEFAULT_PLUGINS as DEFAULT_PLUGINS
from encoders.create import ENCODERS as ENCODERS
from encoders.create import EncoderInfo as EncoderInfo
from encoders.create import EncoderOptionError as EncoderOptionError
from encoders.create import EncoderRegistrationError as EncoderRegistrationError
from encoders.create import UnknownEncoderError as UnknownEncoderError
from encoders.create import create_encoder as create_encoder
from encoders.create import encoder_info as encoder_info
from encoders.create import encoder_infos as encoder_infos
from encoders.create import list_encoders as list_encoders
from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec as hookspec
from encoders.plugins import load_plugins as load_plugins
from encoders.plugins import plugin_errors as plugin_errors
from encoders.plugins import plugin_manager as plugin_manager
from encoders.weights import WeightsNotFoundError as WeightsNotFoundError
from mat.shared.registry import Entry as Entry
from mat.shared.registry import RegistrationError as RegistrationError
from mat.shared.registry import Registry as Registry
from mat.shared.registry import UnknownNameError as UnknownNameError
