"""The run's recording: what the loop hands over (`recording`), the MCAP it becomes
(`telemetry`), and the ROS 2 messages in it (`cdr`)."""
