"""LeRobot policy plugin ``orthoskill`` (imported by LeRobot's ``register_third_party_plugins()``)."""
