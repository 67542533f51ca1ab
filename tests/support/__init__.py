"""Helpers the tests share: the virtual-time fault harness and live rig, stand-in plants
and responders, Zenoh and SITL processes, a test PKI. Not tests themselves."""
