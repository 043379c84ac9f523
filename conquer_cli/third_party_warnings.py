"""Third-party warnings a user can do nothing about, kept off the console (``--debug`` lists each once).

Each is a library talking to its own maintainers: spconv indexes a tensor with a list (a
deprecation inside spconv 2.3, every forward), torch.fx says ``is_fx_tracing`` changed meaning
(once per process, when spconv imports it). Any other warning still prints.
"""

from __future__ import annotations

import logging
import warnings

#: (category, message regex) of the warnings filtered.
FILTERED_WARNINGS: tuple[tuple[type[Warning], str], ...] = (
    (UserWarning, r"Using a non-tuple sequence for multidimensional indexing is deprecated"),
)
#: Loggers of third-party libraries whose warnings are filtered (errors still print).
FILTERED_LOGGERS = ("torch.fx._symbolic_trace",)


_installed: set[bool] = set()


def filter_third_party_warnings(debug: bool) -> None:
    """Hide the known third-party warnings; with ``debug`` list each once per process (not once per
    call site, nor on every forward). Installed once per mode: every change to the filters clears
    Python's record of what was shown once (each stage of `conquer run` would show them again)."""
    if debug in _installed:
        return
    _installed.add(debug)
    for category, message in FILTERED_WARNINGS:
        warnings.filterwarnings("once" if debug else "ignore", message=message, category=category)
    if debug:
        return
    for name in FILTERED_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)
