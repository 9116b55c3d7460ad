"""Reading and writing: sequences, images, atomic files."""
