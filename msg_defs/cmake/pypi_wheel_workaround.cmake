# The ROS 2 Kilted wheels on PyPI export *__rosidl_generator_py targets whose
# INTERFACE_INCLUDE_DIRECTORIES name the Python include folder of the machine
# that built the wheels, which does not exist here. Reset those targets to this
# interpreter's headers, but only for targets whose recorded folders are missing,
# so that a colcon build on a real ROS 2 install is unaffected.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_directory_property(_genie4d_imported IMPORTED_TARGETS)
foreach(_genie4d_t ${_genie4d_imported})
  if(_genie4d_t MATCHES "__rosidl_generator_py$")
    get_target_property(_genie4d_inc ${_genie4d_t} INTERFACE_INCLUDE_DIRECTORIES)
    set(_genie4d_missing FALSE)
    foreach(_genie4d_dir ${_genie4d_inc})
      if(NOT _genie4d_dir MATCHES "^\\$<" AND NOT EXISTS "${_genie4d_dir}")
        set(_genie4d_missing TRUE)
      endif()
    endforeach()
    if(_genie4d_missing)
      message(STATUS "genie4d: resetting include path of ${_genie4d_t} (PyPI wheel build path)")
      set_target_properties(${_genie4d_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES
        "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endif()
endforeach()
