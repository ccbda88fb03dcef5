"""`python -m services.planner`: run the planner service until SIGTERM or SIGINT."""

from services.planner.service import main

raise SystemExit(main())
