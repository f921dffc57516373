"""`python -m cpig_jax.run`: the training command (cpig_jax.cli.run), kept at this name as the main entry."""

from cpig_jax.cli.run import main

if __name__ == "__main__":
    raise SystemExit(main())
