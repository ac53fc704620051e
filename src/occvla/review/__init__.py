"""`occvla review`: a local web page where a person accepts, edits or rejects annotated chains."""
