"""Tools: procedural generation, the part model, export to URDF/OBJ and loading users' meshes."""

from keto.tools.generator import BUILTIN_SETS, SET_SIZE, builtin_set, generate_tool
from keto.tools.model import MassProperties, Part, Tool

__all__ = ["BUILTIN_SETS", "SET_SIZE", "MassProperties", "Part", "Tool", "builtin_set", "generate_tool"]
