"""The platforms a scenario or system config can name: a typed variant of their parameters,
``platform: !MagMan {...}`` (the default when untagged), ``!DepMan {...}`` or ``!AcouMan {...}``
(typed_config's tagged unions), and what each variant builds.

MagMan's coils are planned with their activations in the transcription (planning/), the other two
in their reachable force set (:mod:`~magman_drake.model.force_set_platform`); this module is the
one registry from a parameter type to its platform object, its name and its default system config.
"""

from magman_drake.model.acouman import AcouManParams
from magman_drake.model.acouman_platform import AcouManPlatform
from magman_drake.model.depman import DepManParams
from magman_drake.model.depman_platform import DepManPlatform
from magman_drake.model.force_set_platform import ForceSetPlatform
from magman_drake.model.platform import PlatformParams

#: the field type of ``platform:`` (MagMan first: an untagged mapping is MagMan's)
PlatformVariant = PlatformParams | DepManParams | AcouManParams

# parameter type -> the ForceSetPlatform it builds
FORCE_SET_PLATFORMS = {DepManParams: DepManPlatform, AcouManParams: AcouManPlatform}
# parameter type -> the system config `magman sim` / `magman plan` use when none is given
DEFAULT_SYSTEMS = {PlatformParams: "simulation.yaml", DepManParams: "depman.yaml", AcouManParams: "acouman.yaml"}
# parameter type -> the platform's name for people
NAMES = {PlatformParams: "MagMan", DepManParams: "DEPMan", AcouManParams: "AcouMan"}


def force_set_platform(params) -> ForceSetPlatform | None:
    """The ForceSetPlatform of ``params`` (DEPMan, AcouMan), or None for MagMan's coils."""
    make = FORCE_SET_PLATFORMS.get(type(params))
    return None if make is None else make(params)


def platform_name(params) -> str:
    return NAMES[type(params)]


def default_system(params) -> str:
    """The bundled system config (a file name in systems/) for a scenario on this platform."""
    return DEFAULT_SYSTEMS[type(params)]
