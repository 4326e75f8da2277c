"""Controllers: pure, synchronous, no MAVLink or asyncio (see base.FlightController)."""
