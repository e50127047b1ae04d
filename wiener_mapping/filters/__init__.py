"""Online filters that learn the map while localizing the vehicle (one file per filter)."""
