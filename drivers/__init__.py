"""Hardware protocols only, one room per job; imports nothing else of the project.

- `drivers.can`: CAN transports and the network shim (python-can buses, several buses, fast slcan);
- `drivers.canopen`: NMT, SDO, PDO layouts from EDS files, the rig file, start-up checks, health, encoders, drives;
- `drivers.cmm`: coordinate measuring machines (the serial CMM);
- `drivers.errors`: the typed errors every room raises.

This package imports none of its rooms, so that importing one (or a codec module of one) loads only that room.
"""
