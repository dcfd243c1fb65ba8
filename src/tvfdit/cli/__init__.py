"""The ``tvfdit`` command line (:mod:`tvfdit.cli.app`), one module per command."""

from tvfdit.cli.app import USER_ERRORS, build_parser, error_message, main, user_error

__all__ = ["USER_ERRORS", "build_parser", "error_message", "main", "user_error"]
