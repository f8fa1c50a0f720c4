"""Reading and writing: volumes, OpenVDB grids, Mantaflow caches, cameras, .blend scenes, images.

``volume``       the :class:`~.volume.Volume` (density + exact index->world matrix) and atomic writes
``vdb``          OpenVDB grids as dense arrays (Blender's bundled ``openvdb`` module)
``mantaflow``    a smoke domain's cache, cropped and placed exactly as Blender renders it
``camera``       a bpy-free pinhole / orthographic :class:`~.camera.CameraSpec`
``blend``        a ``.blend``'s domain and camera, read in a child process that has the bpy module
``blender_domain``, ``blender_camera``  plain dicts from Blender objects (attribute reads only, no bpy import)
``imageio``      EXR and PNG writers
"""
