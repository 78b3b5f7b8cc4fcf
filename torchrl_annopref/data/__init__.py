from torchrl_annopref.data.preference_buffer import SEGMENT_KEYS, PreferenceBuffer, PreferenceStoreError
from torchrl_annopref.data.segments import TrajectoryBuffer

__all__ = ["SEGMENT_KEYS", "PreferenceBuffer", "PreferenceStoreError", "TrajectoryBuffer"]
