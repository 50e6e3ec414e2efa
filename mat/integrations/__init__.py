"""Integrations of `mat` with training frameworks, each imported only when used.

`mat.integrations.transformers`: `attach` a perturbation to a Hugging Face model's input
embeddings, and `AdversarialHFTrainer`, a `transformers.Trainer` that runs the method's passes in
every training step. `import mat` never imports these: `mat` needs torch alone.
"""
