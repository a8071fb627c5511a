<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lhdyn_ros</name>
  <version>0.1.0</version>
  <description>Learned long-horizon quadrotor dynamics (decoupled TCN, multi-step loss) from flight bags, served as 60-step forecasts.</description>
  <maintainer email="dev@lhdyn-ros.invalid">lhdyn_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <!-- ROS: the node's client library, messages, parameter descriptors and share-directory lookup -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <!-- Python (rosdep keys of rosdistro's rosdep/python.yaml) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <!-- tests; lhdyn simulate's rotorpy and lhdyn export's onnx have no rosdep key (pip: requirements.txt) -->
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-yaml</test_depend>
  <test_depend>python3-scipy</test_depend>
  <test_depend>python3-onnxruntime-pip</test_depend>
  <test_depend>python3-tensorboard-pip</test_depend>
  <test_depend>python3-ruff-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
