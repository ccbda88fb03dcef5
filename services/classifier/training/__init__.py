"""Training the grasp classifier (torch; the `train` extra). The service never imports this."""
