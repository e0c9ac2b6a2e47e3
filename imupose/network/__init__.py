"""The BiRAE network: the scanned bidirectional LSTM and the encoder/decoder heads."""
