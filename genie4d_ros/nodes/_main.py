"""The one ``main()`` of every node: init, spin, clean shutdown on Ctrl-C / SIGTERM with files closed."""
from __future__ import annotations

import signal
import sys
from collections.abc import Callable

from genie4d_core.errors import Genie4DError


def _interrupt(signum: int, frame: object) -> None:
    """SIGINT / SIGTERM -> KeyboardInterrupt in the main thread, once: a second signal during the clean-up is left to
    rclpy's own handler (the context is shut down already), so the files are still closed."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def run_node(name: str, factory: Callable[[], object], argv: list[str] | None = None,
             spin: Callable[[object], None] | None = None) -> int:
    """Create the node with ``factory()`` and spin it (or run ``spin(node)``) until shutdown.

    Exit codes: 0 after a clean stop (also on SIGINT/SIGTERM), 2 when the node refuses its configuration (the
    Genie4DError message goes to stderr). The node's ``close()`` (if any) runs before the context goes away.

    SIGINT and SIGTERM stop the node in every state: Python handlers installed before ``rclpy.init`` (which chains to
    them) raise KeyboardInterrupt in the main thread, so a node that is still importing torch or loading a checkpoint
    in its constructor stops at once instead of after the loading (rclpy's own handler only shuts the context down,
    which a constructor does not notice).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        rclpy.init(args=argv if argv is not None else sys.argv)
        node = factory()
        if spin is not None:
            spin(node)
        else:
            rclpy.spin(node)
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
