"""Hardware drivers of rqd (asyncio transports) and, under ``fake``, the hardware-in-the-loop
fakes and the simulated vehicle."""
