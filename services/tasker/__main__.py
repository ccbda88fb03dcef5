"""`python -m services.tasker`: run the tasker service until SIGTERM or SIGINT."""

from services.tasker.service import main

raise SystemExit(main())
