"""The bus: the messages, their key expressions, and Zenoh sessions."""
