"""`python -m services.classifier`: run the classifier service until SIGTERM or SIGINT."""

from services.classifier.service import main

raise SystemExit(main())
