"""Pure numerics of rqd: vehicle models, MPC, transition controller, allocation.

Nothing here does I/O, keeps a clock or imports asyncio, zenoh, can or mavsdk.
"""
