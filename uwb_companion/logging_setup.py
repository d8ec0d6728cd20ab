"""Logging setup: stderr for journald, optionally a rotating file (``[logging]``).

Shell-side helper, called once per process by the command line (``cli.main``) and by ``run``
once the config is read (its ``[logging]`` section); nothing else configures logging (ruff bans
``logging.basicConfig``). Library modules only do ``logging.getLogger(__name__)``.
"""

from __future__ import annotations

import logging.config
from pathlib import Path
from typing import Any, Final

from uwb_companion.errors import ConfigError

__all__ = ["LOG_FORMAT", "setup_logging"]

LOG_FORMAT: Final = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def setup_logging(
    level: str = "INFO", file: str = "", max_mb: float = 10.0, backups: int = 3
) -> None:
    """Logs to stderr (journald picks it up); optionally also a rotating file."""
    handlers: dict[str, Any] = {
        "stderr": {
            "class": "logging.StreamHandler",
            "stream": "ext://sys.stderr",
            "formatter": "plain",
        }
    }
    if file:
        try:
            Path(file).parent.mkdir(parents=True, exist_ok=True)
            with open(file, "a", encoding="utf-8"):
                pass
        except OSError as exc:
            raise ConfigError(
                f"[logging].file {file!r} cannot be written ({exc.strerror}); expected a "
                'writable path, or "" for stderr only'
            ) from exc
        handlers["file"] = {
            "class": "logging.handlers.RotatingFileHandler",
            "filename": file,
            "maxBytes": int(max_mb * 1024 * 1024),
            "backupCount": backups,
            "formatter": "plain",
            "encoding": "utf-8",
        }
    logging.config.dictConfig(
        {
            "version": 1,
            "disable_existing_loggers": False,
            "formatters": {"plain": {"format": LOG_FORMAT}},
            "handlers": handlers,
            "root": {"level": level.upper(), "handlers": list(handlers)},
        }
    )
