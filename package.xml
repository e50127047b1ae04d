<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wiener_mapping</name>
  <version>0.1.0</version>
  <description>
    Online seabed mapping with simultaneous localization for AUVs: a Fourier seabed model learned
    by the parallel point filter, with batch refinement by the dual state-parameter estimator.
  </description>
  <maintainer email="maintainers@wiener-mapping.invalid">wiener_mapping maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every package the code imports. rosbags and mcap are on PyPI only: with colcon, install
       them with pip into the Python that runs the nodes (README, "With an installed ROS 2 Jazzy");
       rosdep resolves their -pip keys where its sources list them. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <!-- optional: report.png and progress bars (wiener-mapping map), a dask cluster -->
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- optional: map.tif (wiener_mapping.io.geotiff) -->
  <exec_depend>python3-rasterio</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-mcap-ros2-support-pip</test_depend>
  <test_depend>python3-pyproj</test_depend>
  <test_depend>python3-xarray</test_depend>
  <test_depend>python3-cfchecker-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
