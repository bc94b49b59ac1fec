"""``python -m pedpnp.evaluate``: the spelling of :mod:`pedpnp.cli.evaluate` that the README and dvc.yaml use."""

from pedpnp.cli.evaluate import main

if __name__ == "__main__":
    main()
