"""Progressive local submaps (PLGSLAM Sec. 3.1): storage, fusion and the manager."""
from .fusion import FusedField, StreamedBlend, idw_weight
from .manager import SubmapManager
from .storage import Submap

__all__ = ["FusedField", "StreamedBlend", "Submap", "SubmapManager", "idw_weight"]
