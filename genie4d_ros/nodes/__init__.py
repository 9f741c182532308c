"""One rclpy node class per module; each module also has ``main()`` (a console executable)."""
