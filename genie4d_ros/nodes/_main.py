"""The one ``main()`` of every node: init, spin, clean shutdown on Ctrl-C / SIGTERM with files closed."""
from __future__ import annotations

import sys
from collections.abc import Callable

from genie4d_core.errors import Genie4DError


def run_node(name: str, factory: Callable[[], object], argv: list[str] | None = None,
             spin: Callable[[object], None] | None = None) -> int:
    """Create the node with ``factory()`` and spin it (or run ``spin(node)``) until shutdown.

    Exit codes: 0 after a clean stop (also on SIGINT/SIGTERM), 2 when the node refuses its configuration (the
    Genie4DError message goes to stderr). The node's ``close()`` (if any) runs before the context goes away.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=argv if argv is not None else sys.argv)
    node = None
    try:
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
