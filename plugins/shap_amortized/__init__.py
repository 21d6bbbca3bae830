"""``shap_amortized``: Kernel SHAP amortized by a trained network (FastSHAP), one forward per explanation."""
