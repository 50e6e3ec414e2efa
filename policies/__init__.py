"""The reference policy (MAPer performer + Questioner), its variants (DialMAT, the
baseline, the paper's ablations), training and online inference. Not built yet; see issue 5."""
