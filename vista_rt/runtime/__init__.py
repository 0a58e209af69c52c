"""The asyncio runtime: clocks, periodic tasks, ring buffers, the service that wires them."""
