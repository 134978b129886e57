"""Protocol definitions of the rig, each defined once; pure code, no I/O.

- ``robot.dbc``: the CAN frames of one robot bus (the single source of truth);
- :mod:`protocols.can_codec`: typed, strict codec compiled from that DBC;
- :mod:`protocols.can_layout`: the DBC-to-``struct`` compiler under it;
- :mod:`protocols.neighbour`: Zenoh key expressions and the neighbour-state schema;
- :mod:`protocols.busload`: a CAN frame's exact length on the wire, and a bus-load meter.
"""

# Compiled modules or their sources: decided before any of them is imported (formation_sil_native).
import formation_sil_native

formation_sil_native.install()
