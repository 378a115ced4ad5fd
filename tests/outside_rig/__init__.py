"""An outside rig: CiA 406 sensors, CiA 408 axis drives and an I++ DME CMM that are not this project's simulator.

Written apart from sim_backend (nothing of it is imported), from the standards' pages and the device files:
the CAN devices are the python `canopen` library's LocalNode (its SDO server, NMT slave, heartbeat producer and
PDO maps) on the shipped EDS files, with the profiles' behaviours added; the CMM is an I++ DME server written from
the specification's transcripts. The plant is a perturbed geometry (the hidden truth, drawn from a seed) whose legs
follow their drives' set-points as first-order lags. `python3 -m tests.outside_rig --help` runs it as a process
that prints its endpoints as one JSON line and serves until SIGTERM or SIGINT. docs/testing.md, "The outside rig".
"""
