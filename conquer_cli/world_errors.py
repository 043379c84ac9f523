"""OS errors that come from the machine (a full disk, no permission, a failing disk), not from
a bug: one line naming the file and what to do, instead of an internal error."""

from __future__ import annotations

import errno

#: OS errors that come from the machine, not from a bug: what each means for the user.
_WORLD_ERRORS = {
    errno.ENOSPC: "no space left on the device; free some (or choose another output folder) and re-run: "
                  "finished work is kept and resumes",
    errno.EDQUOT: "disk quota exceeded; free some and re-run: finished work is kept and resumes",
    errno.EACCES: "permission denied; choose a folder you can write, or fix its permissions",
    errno.EPERM: "operation not permitted; choose a folder you can write, or fix its permissions",
    errno.EROFS: "read-only file system; choose a writable output folder",
    errno.EIO: "input/output error: the disk or network file system failed; check it and re-run",
}


def world_error(exc: BaseException) -> str | None:
    """One line for an OS error of the machine (a full disk, no permission), naming the file;
    None for any other exception (a bug stays an internal error)."""
    if not isinstance(exc, OSError) or exc.errno not in _WORLD_ERRORS:
        return None
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{_WORLD_ERRORS[exc.errno]} ({exc.strerror or errno.errorcode.get(exc.errno, '')})"
