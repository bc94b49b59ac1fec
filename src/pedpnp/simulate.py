"""``python -m pedpnp.simulate``: the spelling of :mod:`pedpnp.cli.simulate` that the README and dvc.yaml use."""

from pedpnp.cli.simulate import main

if __name__ == "__main__":
    main()
