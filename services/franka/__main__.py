"""`python -m handover.services.franka`: run the Franka driver until SIGTERM or SIGINT."""

from handover.services.franka.service import main

raise SystemExit(main())
