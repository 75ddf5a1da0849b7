cmake_minimum_required(VERSION 3.21)  # 3.21: DIRECTORY property IMPORTED_TARGETS
project(tf2_msgs)

if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
  set(CMAKE_CXX_STANDARD_REQUIRED ON)
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES builtin_interfaces geometry_msgs
)

# The ros-jazzy-* PyPI wheels were built in a manylinux image: their exported
# *__rosidl_generator_py targets carry the build machine's Python and NumPy include
# directories (/opt/python/cp311-cp311/...), which do not exist here, so CMake's generate
# step fails ("Imported target ... includes non-existent path"). Point them at this
# interpreter's directories (found by rosidl_generator_py's find_package(Python3 ... NumPy)).
# Harmless on a regular ROS install (nothing matches).
get_directory_property(_imported IMPORTED_TARGETS)
foreach(_t IN LISTS _imported)
  get_target_property(_inc ${_t} INTERFACE_INCLUDE_DIRECTORIES)
  if(_inc AND "${_inc}" MATCHES "/opt/python/")
    set(_fixed)
    foreach(_d IN LISTS _inc)
      if(_d MATCHES "^/opt/python/.*/numpy/")
        list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
      elseif(_d MATCHES "^/opt/python/.*/include/python")
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
      else()
        list(APPEND _fixed "${_d}")
      endif()
    endforeach()
    list(REMOVE_DUPLICATES _fixed)
    set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
  endif()
endforeach()

ament_package()
