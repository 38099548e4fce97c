"""Logging set-up shared by the command lines: our messages at INFO, other libraries quiet."""

from __future__ import annotations

import logging
import sys

PACKAGES = ("fv_runtime", "fv_export", "fv_training")


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    """Messages of fv's packages to stderr at INFO (DEBUG with ``verbose``, WARNING with
    ``quiet``); third-party libraries only at WARNING."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    for name in PACKAGES:
        logging.getLogger(name).setLevel(level)
