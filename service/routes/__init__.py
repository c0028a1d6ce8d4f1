"""The API's routers, one module per resource: health, scenes, worlds, learner."""
