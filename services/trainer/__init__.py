"""The trainer side of the service: the HTTP feedback source (and, on Ray, the trainer actor)."""
