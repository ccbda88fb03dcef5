"""The FastAPI operator panel: REST, live updates and a web page over the bus."""
