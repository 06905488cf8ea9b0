"""The floor every role stands on: the config mechanism, the role interfaces, the transports.

* :mod:`runtime.config`: frozen, validated, documented dataclasses (every role's config);
* :mod:`runtime.interfaces`: the small interfaces roles are written against (Acme ``core.py``);
* :mod:`runtime.transport`: those interfaces in-process (serial placement) and over Zenoh (cluster);
* :mod:`runtime.node` / :mod:`runtime.session`: a role's Zenoh session, status, stop and liveliness;
* :mod:`runtime.files`: atomic writes that survive a full disk.

It imports only :mod:`protocol` (the wire format) and third-party packages, never a role.
"""
