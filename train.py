"""Train a planner: `python train.py --config configs/care.py[:smoke]` (the installed command is
`care-train`; both run care_jax.cli.train.main, whose docstring lists the options)."""

from care_jax.cli.train import main

if __name__ == "__main__":
    main()
