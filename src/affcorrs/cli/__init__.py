"""The command line: ``affcorrs <command>``. :mod:`~affcorrs.cli.main` builds the parser and runs a
command; :mod:`~affcorrs.cli.args` holds every option and parser shared by several commands; one
module per command family (``library``, ``skill``, ``eval``, ``label``, ``serve``, ``sim``) and
:mod:`~affcorrs.cli.multitarget` (many targets of one ``transfer``). Nothing below imports it."""

from __future__ import annotations

from .main import build_parser, main

__all__ = ["build_parser", "main"]
