"""wiener_mapping_sim: simulated AUV surveys over a Fourier seabed (ROS-free core plus a node)."""
