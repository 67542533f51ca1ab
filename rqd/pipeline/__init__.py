"""One control tick's pipeline: ports, derived quantities, pose source, tick, dispatch, state."""
