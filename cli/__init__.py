"""The ``sinusim`` command line: the composition root, on top of every other layer.

``sinusim.cli.main:main`` parses the command line and wires the layers
together (``serve`` builds the web app from ``sinusim.web``, ``bench`` runs
``sinusim.bench``); nothing below imports this package.
"""
