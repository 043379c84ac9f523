"""`python -m conquer ...`: the `conquer` command itself (the one library module that reaches the CLI:
an entry point, which nothing imports)."""

from conquer_cli.app import main

if __name__ == "__main__":
    main()
