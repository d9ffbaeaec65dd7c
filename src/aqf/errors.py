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


# errno values that mean "the disk cannot take this write", whatever wrote it
_DISK_ERRNOS = {
    "ENOSPC": "no space left on the device",
    "EDQUOT": "disk quota exceeded",
    "EROFS": "read-only file system",
    "EFBIG": "file too large for this file system",
}
# libraries that wrap the OS error in their own type keep its text (safetensors, torch.save, arrow)
_DISK_TEXTS = {
    "No space left on device": "ENOSPC",
    "Disk quota exceeded": "EDQUOT",
    "Read-only file system": "EROFS",
    "File too large": "EFBIG",
}


def disk_error_message(exc: BaseException) -> str | None:
    """One line for an error caused by a full, read-only or quota-limited disk (the file named when
    known), or None when ``exc`` is something else. Checked through the exception's causes."""
    import errno as errno_mod

    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        name = errno_mod.errorcode.get(getattr(e, "errno", None) or -1) if isinstance(e, OSError) else None
        if name is None:
            name = next((n for text, n in _DISK_TEXTS.items() if text in str(e)), None)
        if name in _DISK_ERRNOS:
            where = getattr(e, "filename", None)
            place = f" while writing '{where}'" if where else ""
            return (
                f"{_DISK_ERRNOS[name]}{place} ({name}); free space (or choose another --out) and re-run: "
                "resumable commands continue from their last finished step"
            )
        e = e.__cause__ or e.__context__
    return None
