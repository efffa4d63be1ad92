"""The model: HTT's boxes as pure Flax modules, one parameter pytree.

  tokenizers  patches of a window: tubelets (optical), time patches (taxel); masks with static shapes
  positions   fixed sin-cos embeddings (2-D space + time, 1-D time)
  blocks      transformer blocks (self-attention, cross-attention)
  encoders    E_i: patch projection + positions + blocks, one per sensor
  trunk       T: the shared self-attention trunk
  decoders    D_i: MAE decoders with mask tokens
  predictors  P_ij: cross-sensor latent predictors
  summaries   what the summary heads predict (not in the paper): a window's levels and texture
  htt         HTT: the parts assembled (`{'encoders', 'trunk', 'decoders', 'predictors'}`), embed()
"""
