"""The paper's CoT annotation pipeline: a vision LLM over an OpenAI-compatible endpoint writes each key
frame's scene description and chain of thought; every reply is checked against the annotations."""
