"""candiag: runtime diagnosis and repair of robot control software on CAN.

The pure core (``candiag.model``, ``candiag.diagnosis``, ``candiag.repair``,
``candiag.simulate``) imports only the standard library and candiag itself;
everything that touches a bus, a process or the network lives at the edges.
"""

__version__ = "0.1.0"
