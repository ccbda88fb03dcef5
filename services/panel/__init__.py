"""The FastAPI operator panel: REST, live updates and a web page over the bus.

``service.py`` is the shell (bus subscriptions into the store, uvicorn on a thread);
``store.py`` keeps what the bus said, with the finished trials in ``ledger.py`` (SQLite, first
record of an id wins) as far as ``intake.py`` accepts them (the tasker's, checked, capped);
``app.py`` builds the HTTP surface from ``models.py`` (the documents), ``guard.py`` (the Host
allow-list and security headers), ``auth.py`` (the bearer token), ``deps.py`` (what a route may
ask for), ``outbox.py`` (what the panel may publish) and ``routers/`` (the operations, one per tag).
``bench.py`` measures estop latency through real processes.
"""
