"""The pipeline's one error type."""

from conquer.errors import ConquerError


class PipelineError(ConquerError):
    """A pipeline file that cannot run, or a stage that failed."""
