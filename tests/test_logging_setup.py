"""Logging setup in its own module (issue 17): stderr, a rotating file, a clear error."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from uwb_companion.errors import ConfigError
from uwb_companion.logging_setup import LOG_FORMAT, setup_logging


@pytest.fixture
def restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in root.handlers:
        if h not in handlers:
            h.close()
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.mark.usefixtures("restore_logging")
def test_a_log_file_gets_the_records(tmp_path: Path) -> None:
    log = tmp_path / "sub" / "uwb.log"
    setup_logging("DEBUG", str(log), max_mb=1.0, backups=1)
    logging.getLogger("uwb_companion.test").info("hello %d", 42)
    for h in logging.getLogger().handlers:
        h.flush()
    text = log.read_text(encoding="utf-8")
    assert "INFO    uwb_companion.test: hello 42" in text
    assert LOG_FORMAT.startswith("%(asctime)s")


def test_an_unwritable_log_file_is_a_config_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match=r"\[logging\]\.file .* cannot be written"):
        setup_logging("INFO", str(blocker / "uwb.log"))
