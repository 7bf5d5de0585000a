"""Evaluation of a finished reconstruction: image metrics, geometry metrics, ACR."""
