"""The `conquer` command line: a thin typer layer over the conquer library."""
