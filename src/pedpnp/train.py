"""``python -m pedpnp.train``: the spelling of :mod:`pedpnp.cli.train` that the README and dvc.yaml use."""

from pedpnp.cli.train import cli

if __name__ == "__main__":
    cli()
