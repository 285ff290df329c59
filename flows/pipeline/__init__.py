"""Running flows: flow files (flowdef), the runner that plans, caches and executes stages, worker pools."""
