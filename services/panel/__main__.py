"""`python -m services.panel`: run the panel service until SIGTERM or SIGINT."""

from services.panel.service import main

raise SystemExit(main())
