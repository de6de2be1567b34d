"""The add-on's parts that need no Blender: never imports bpy (a test holds it to that)."""
