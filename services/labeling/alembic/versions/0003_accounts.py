"""accounts: the table of every token holder is `account` (it held all roles as `annotator`)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 06:20:00
"""

from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # SQLite (>= 3.26) and PostgreSQL carry the foreign keys of the other tables along
    op.rename_table('annotator', 'account')
    op.drop_index('ix_annotator_name', table_name='account')
    op.create_index('ix_account_name', 'account', ['name'], unique=True)
    op.drop_index('ix_api_token_annotator_id', table_name='api_token')
    with op.batch_alter_table('api_token', schema=None) as batch_op:
        batch_op.alter_column('annotator_id', new_column_name='account_id')
    op.create_index('ix_api_token_account_id', 'api_token', ['account_id'], unique=False)
    with op.batch_alter_table('assignment', schema=None) as batch_op:
        batch_op.alter_column('annotator_id', new_column_name='account_id')


def downgrade() -> None:
    with op.batch_alter_table('assignment', schema=None) as batch_op:
        batch_op.alter_column('account_id', new_column_name='annotator_id')
    op.drop_index('ix_api_token_account_id', table_name='api_token')
    with op.batch_alter_table('api_token', schema=None) as batch_op:
        batch_op.alter_column('account_id', new_column_name='annotator_id')
    op.create_index('ix_api_token_annotator_id', 'api_token', ['annotator_id'], unique=False)
    op.drop_index('ix_account_name', table_name='account')
    op.create_index('ix_annotator_name', 'account', ['name'], unique=True)
    op.rename_table('account', 'annotator')
