"""The robots: one robot's mind (maps, fusion, neighbour choice), controllers and the
embedded team loop.  numpy only: no torch, no zenoh, no asyncio, no I/O."""
