"""`python -m handover.services.ros_bridge`: run the ROS 2 bridge until SIGTERM or SIGINT."""

from handover.services.ros_bridge.service import main

raise SystemExit(main())
