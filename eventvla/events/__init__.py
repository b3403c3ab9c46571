"""Event supervision: Algorithm 1 labels (:mod:`.labels`), the event-pair shards (:mod:`.shards`),
the build stage (:mod:`.build`), and the event decoder.

Usage:
    from eventvla.events.shards import EventStore
    store = EventStore("runs/x/events")
"""
