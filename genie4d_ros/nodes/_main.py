"""The one ``main()`` of every node: init, spin, clean shutdown on Ctrl-C / SIGTERM with files closed."""
from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

from genie4d_core.errors import Genie4DError

_constructing = False  # True while the node's constructor runs (the only time a signal raises KeyboardInterrupt)


def _interrupt(signum: int, frame: object) -> None:
    """SIGINT / SIGTERM (chained after rclpy's handler, which shuts the context down): while the node is being built
    (torch imports, model loading) raise KeyboardInterrupt, once; while it spins, the context going away already ends
    the spin, and an exception raised into the executor's internals would only add noise."""
    global _constructing
    if _constructing:
        _constructing = False
        raise KeyboardInterrupt


def stopped_by_shutdown(node, exc: BaseException) -> bool:
    """True when ``exc`` (raised by a publish from a worker thread) only says the node's context was shut down by a
    signal meanwhile: the thread should end quietly then, anything else is a real error."""
    from rclpy._rclpy_pybind11 import RCLError

    return isinstance(exc, RCLError) and not node.context.ok()


def run_node(name: str, factory: Callable[[], object], argv: list[str] | None = None,
             spin: Callable[[object, object], None] | None = None) -> int:
    """Run the node (see :func:`serve`) and end the process with its exit code at once: once ``close()`` has closed
    the files and rclpy is shut down, the interpreter's own teardown of torch and of daemon threads still takes
    about a second on a loaded 2-core machine, which a node stopping within 2 s cannot spend."""
    code = serve(name, factory, argv, spin)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def serve(name: str, factory: Callable[[], object], argv: list[str] | None = None,
          spin: Callable[[object, object], None] | None = None) -> int:
    """Create the node with ``factory()`` and spin it (or run ``spin(node, executor)``) until shutdown.

    Exit codes: 0 after a clean stop (also on SIGINT/SIGTERM), 2 when the node refuses its configuration (the
    Genie4DError message goes to stderr). The node's ``close()`` (if any) runs before the context goes away.

    SIGINT and SIGTERM stop the node in every state: Python handlers installed before ``rclpy.init`` (which chains to
    them) raise KeyboardInterrupt in the main thread while the constructor runs, so a node that is still importing
    torch or loading a checkpoint stops at once instead of after the loading (rclpy's own handler only shuts the
    context down, which a constructor does not notice).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    global _constructing
    node = None
    try:
        _constructing = True
        rclpy.init(args=argv if argv is not None else sys.argv)
        # The node's executor is built before the node reports ready: rclpy's global executor is dropped when a
        # signal shuts the context down, and one built afterwards (between "ready" and the spin) fails half-way
        # and prints a traceback from its __del__.
        executor = SingleThreadedExecutor()
        node = factory()
        _constructing = False
        if spin is not None:
            spin(node, executor)
        else:
            rclpy.spin(node, executor)
    except Genie4DError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():  # a real failure, not the context going away under a SIGTERM
            raise
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
