"""The exit codes of every `conquer` command, in one table (the README and `conquer --help` print it)."""

from __future__ import annotations

#: code -> meaning.
EXIT_CODES: dict[int, str] = {
    0: "success (also `prepare --skip-corrupt` that skipped segments: listed at the end and in the manifest)",
    1: "the command failed: bad or missing data, a failed run, an internal error (one `error:` line)",
    2: "bad usage: an unknown option or an invalid option value",
    130: "interrupted by Ctrl-C (SIGINT); `conquer train` first finishes its step and saves a resumable checkpoint",
    143: "stopped by SIGTERM (a scheduler's preemption); `conquer train` first finishes its step and saves a "
         "resumable checkpoint",
}
OK, FAILED, USAGE, INTERRUPTED, TERMINATED = EXIT_CODES


def exit_code_help() -> str:
    """The table as a help epilog: one line per code."""
    return "Exit codes: " + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items()) + "."
