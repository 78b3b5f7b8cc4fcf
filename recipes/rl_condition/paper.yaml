# @package _global_
# The paper's saliency loss, as a reference (the quick preset's standardised logits and SmoothGrad K = 4).
defaults:
  - override /method: annopref
reward:
  explanation: saliency
  structural_coef: 0.1
