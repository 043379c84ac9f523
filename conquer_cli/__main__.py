"""`python -m conquer_cli ...` (and `torchrun -m conquer_cli ...`)."""

from conquer_cli.app import main

if __name__ == "__main__":
    main()
