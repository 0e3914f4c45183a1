"""The visplan playground: a viser app in which every drag re-plans live (``visplan serve``).

Modules: ``server`` (the app and ``serve``), ``state`` (the edited scenario behind one lock),
``worker`` (the re-planning thread), ``plan`` (what is drawn, computed by the core), ``layers``
(scene nodes), ``panels`` (GUI), ``meshes`` (geometry to draw), ``bench`` (drag latency).
"""
