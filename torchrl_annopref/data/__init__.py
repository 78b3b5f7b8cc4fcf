from torchrl_annopref.data.keys import PreferenceKeys
from torchrl_annopref.data.preference_buffer import PreferenceBuffer, PreferenceStoreError
from torchrl_annopref.data.segments import TrajectoryBuffer

__all__ = ["PreferenceBuffer", "PreferenceKeys", "PreferenceStoreError", "TrajectoryBuffer"]
