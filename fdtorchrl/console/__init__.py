"""A browser operator console: watch the deployed policy, take over, hand back (``pip install -e ".[console]"``).

``python recipes/console.py [main-job settings] [--console.NAME VALUE]`` starts a session and
serves its page on 127.0.0.1 (the URL, with the session's token, is printed at start). See
:mod:`fdtorchrl.console.app` (the console and its session), :mod:`fdtorchrl.console.server`
(the web server and the token) and :mod:`fdtorchrl.console.live` (device, env hook, renderer).
"""

from typing import TYPE_CHECKING

from fdtorchrl.console.config import ConsoleConfig

if TYPE_CHECKING:  # what static tools see of the names __getattr__ imports lazily
    from fdtorchrl.console.app import Console as Console, create_session as create_session, open_session as open_session, run as run

__all__ = ["ConsoleConfig", "Console", "create_session", "open_session", "run"]


def __getattr__(name):  # the server's imports only when a console is built
    if name in ("Console", "create_session", "open_session", "run"):
        from fdtorchrl.console import app

        return getattr(app, name)
    raise AttributeError(name)
