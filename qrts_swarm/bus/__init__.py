"""bus: Zenoh sessions and configuration, key expressions, msgpack codec with validation, liveliness and membership. The only package that imports zenoh."""
