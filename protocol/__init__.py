"""protocol: what the processes of a coupled run agree on.

It owns the message types and their binary encoding (`messages`), the Zenoh session
configuration and key expressions (`session`), the interface data (`data`), the case-table
validation helper (`schema`), and the coupling schemes behind the `Participant` API
(`participant`, `acceleration`). The fluid and the structure meet only through this package.
"""
__version__ = "0.1.0"
