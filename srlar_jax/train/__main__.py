"""`python -m srlar_jax.train`: the training and retraining command (`srlar_jax.cli`)."""

from srlar_jax import cli

if __name__ == "__main__":
    raise SystemExit(cli.main())
