"""The stack's processes (router, simulator, controller, bridge, launcher): entry points and their
I/O. Their shared plumbing is :mod:`whleaper.net`, imported first so that math libraries run
single-threaded in every service."""

import whleaper.net  # noqa: F401  (sets the math libraries' thread count before numpy loads)
