"""Logging set-up shared by the CLI and the workflow's scripts."""

from __future__ import annotations

import logging
import sys
import traceback


def setup(log_path: str | None = None, level: int = logging.INFO) -> None:
    """Log to stderr and, when given, to a file (a rule's `log:`)."""
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_path:
        handlers.append(logging.FileHandler(log_path, mode="w"))
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=handlers,
        force=True,
    )


def run_logged(main, log_path: str | None) -> None:
    """Run a workflow step with logging; on failure log one clear line and
    exit non-zero, so the rule's log says what went wrong. The log file
    gets the traceback too (Snakemake points the user at it): an error the
    code did not foresee is found from there."""
    setup(log_path)
    try:
        main()
    except Exception as err:  # the message is the user-facing error
        logging.getLogger("transdyn").error("%s: %s", type(err).__name__, err)
        if log_path:
            with open(log_path, "a") as log:
                traceback.print_exc(file=log)
        raise SystemExit(1) from err
