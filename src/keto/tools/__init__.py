"""Tools: procedural generation, the part model, export to URDF/OBJ and loading users' meshes."""

from keto.tools.export import export_set, export_tool, load_exported
from keto.tools.generator import BUILTIN_SETS, SET_SIZE, SPLIT_SIZES, builtin_set, generate_tool
from keto.tools.loading import load_mesh, load_urdf
from keto.tools.model import MassProperties, Part, Tool
from keto.tools.spec import describe_tools, resolve_tools

__all__ = ["BUILTIN_SETS", "SET_SIZE", "SPLIT_SIZES", "MassProperties", "Part", "Tool", "builtin_set", "describe_tools",
           "export_set", "export_tool", "generate_tool", "load_exported", "load_mesh", "load_urdf",
           "resolve_tools"]
