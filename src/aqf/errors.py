"""User-facing errors. The CLI prints them as one line and exits non-zero."""


class AQFError(Exception):
    """Base class for errors caused by bad input or an unusable environment."""


class ConfigError(AQFError):
    """A config key is unknown, has the wrong type or an invalid value."""


class GLUnavailableError(AQFError):
    """No offscreen OpenGL backend (EGL or OSMesa) could be started."""


class UnreachableGoalError(AQFError):
    """No collision-free path exists to the requested goal."""


class EpisodeFileError(AQFError):
    """An episode file is missing, corrupt or not in the ObjectNav layout."""


def check_choice(what: str, name: str, choices) -> str:
    """Returns ``name`` if it is one of ``choices``, else raises ConfigError listing them."""
    if name not in choices:
        raise ConfigError(f"unknown {what} '{name}' (choose from {', '.join(choices)})")
    return name


def require(cond: bool, msg: str) -> None:
    """Raises ConfigError(msg) unless ``cond`` holds (the config dataclasses' value checks)."""
    if not cond:
        raise ConfigError(msg)
