"""Sub-commands of ``sinusim``: one module each, discovered by ``sinusim.cli.main``.

A module here exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code.
"""


class CliError(Exception):
    """A user error: ``sinusim`` prints it as one line and exits with code 2."""
